"""Output folders checked before anything starts: a folder (not a file), writable, with room.

Every tool that writes a run folder (``blf-fleet run/simulate/campaign``, ``blf-companion``,
``sim-plant``) calls :func:`check_output_dir` first and, on :class:`OutputDirError`, prints its
one line and exits 2: nothing has started. Room is estimated from the mission by
:func:`estimated_bytes` from the log sizes measured on the paper mission (a SITL run of 60 s,
3 vehicles at 100 Hz: controller_<id>.csv 5.08 MB, plant_<id>.csv 2.20 MB over 60 s + landing,
mavlink_<id>.tlog 0.99 MB, setpoints_<id>.csv 0.21 MB), rounded up by about 10 %.

A disk that fills later is handled by the writers themselves (runlog.FailSoftFile).
"""
from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from .mission import Mission

# Bytes per logged row (controller, plant, setpoints) or per control step (tlog: telemetry in,
# setpoint out) [B], measured as above and rounded up.
ROW_BYTES = {"controller": 930, "plant": 410, "setpoints": 40, "tlog": 180}
REPORT_BYTES = 2_000_000          # metrics.json, report.md, plots/*.png, run.json, summaries [B]
SIM_PARTS = ("controller", "plant")
SITL_PARTS = ("controller", "plant", "setpoints", "tlog")
COMPANION_PARTS = ("controller", "tlog")
PLANT_PARTS = ("plant", "setpoints")


class OutputDirError(ValueError):
    """The output folder cannot take the run; the message is one line naming it and why."""


def estimated_bytes(mission: Mission, parts: Iterable[str], *, duration_s: float | None = None,
                    vehicles: int | None = None, report: bool = True) -> int:
    """Bytes a run of ``mission`` writes [B]: the logs ``parts`` (keys of ROW_BYTES) of
    ``vehicles`` vehicles (default: all of them) over the mission (``duration_s``, default the
    mission's), the join and the landing (companion.land_timeout_s, an upper bound), at the
    control rate; plus the report when ``report``."""
    c = mission.companion
    flight_s = (mission.duration_s if duration_s is None else duration_s) + c.join_s + c.land_timeout_s
    rows = mission.rates.control_hz * flight_s * (len(mission.vehicles) if vehicles is None else vehicles)
    return int(rows * sum(ROW_BYTES[p] for p in parts)) + (REPORT_BYTES if report else 0)


def free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still use on the file system of ``path`` [B]."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def check_output_dir(path: Path, needed_bytes: int, flag: str = "--out") -> Path:
    """Create ``path`` if needed and prove it takes files and has ``needed_bytes`` free; returns
    it. Raises OutputDirError (one line, naming ``flag``) for an existing non-folder, a folder
    that cannot be created or written (read-only, no permission) or too little room."""
    path = Path(path)
    where = f"{flag} {path}"
    if path.exists() and not path.is_dir():
        raise OutputDirError(f"{where}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputDirError(f"{where}: cannot create it: {error.strerror or error}") from None
    try:
        with tempfile.TemporaryFile(dir=path):     # what os.access cannot tell (read-only mounts, root)
            pass
    except OSError as error:
        raise OutputDirError(f"{where}: not writable: {error.strerror or error}") from None
    free = free_bytes(path)
    if free < needed_bytes:
        raise OutputDirError(f"{where}: {free / 1e6:.1f} MB free, the run needs about "
                             f"{needed_bytes / 1e6:.1f} MB (estimated from the mission)")
    return path
