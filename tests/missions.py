"""Mission files for tests: a shipped mission shortened, written where a process can read it."""
from pathlib import Path

import yaml

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def shortened(folder: Path, duration_s: float, name: str = "paper_3quads.yaml") -> Path:
    """configs/``name`` with ``duration_s`` [s; mission time], written into ``folder``; its path."""
    raw = yaml.safe_load((CONFIGS / name).read_text())
    raw["duration_s"] = duration_s
    path = folder / f"{Path(name).stem}_{duration_s:g}s.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path
