"""Breach counts of each control-law variant over random perturbations of a mission (fixed seed).

Draws initial position errors (fractions of each Ω), velocity errors, sensor noise and gusts with
tests/perturbation.py, flies each draw offline with ``simulate()`` and prints, per variant, how
many draws ended in a barrier breach (or abort), and the worst barrier margin of the completed ones.
Usage:
  .venv/bin/python bench/perturb_sweep.py configs/paper_3quads.yaml --draws 20 --seed 7 \
      --track 0.6 --pair 0.8 --vel 0.1 --pos-noise 0.003 --vel-noise 0.01 --gust 0.5 --duration 8
"""
import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from perturbation import Perturbation, load_raw, sweep  # noqa: E402

from blf_companion.control.formation import VARIANTS  # noqa: E402
from blf_companion.tools.report import compute_metrics  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config")
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--track", type=float, default=0.6)
    ap.add_argument("--pair", type=float, default=0.8)
    ap.add_argument("--vel", type=float, default=0.1)
    ap.add_argument("--pos-noise", type=float, default=0.0)
    ap.add_argument("--vel-noise", type=float, default=0.0)
    ap.add_argument("--gust", type=float, default=0.0)
    ap.add_argument("--wind", type=float, nargs=3, default=(0.0, 0.0, 0.0))
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS))
    args = ap.parse_args()
    p = Perturbation(args.track, args.pair, args.vel, args.pos_noise, args.vel_noise, args.gust, tuple(args.wind))
    raw = load_raw(args.config)
    print(f"{args.config}: {args.draws} draws, seed {args.seed}, {p}, {args.duration:g} s")
    for variant in args.variants:
        with tempfile.TemporaryDirectory() as tmp:
            results = sweep(raw, p, draws=args.draws, seed=args.seed, variant=variant,
                            duration_s=args.duration, work_dir=tmp)
            margins = []
            for k, status, _ in results:
                if status == "completed":
                    m = compute_metrics(Path(tmp) / f"draw{k}").get("min_barrier_margin")
                    if m is not None:
                        margins.append(m)
        bad = [(k, s, d) for k, s, d in results if s != "completed"]
        worst = f"{min(margins):.3f}" if margins else "n/a"
        print(f"  {variant:12s} breaches/aborts {len(bad):3d}/{args.draws}   worst margin of the rest {worst}")
        for k, s, d in bad[:3]:
            print(f"      draw {k}: {s}: {d}")


if __name__ == "__main__":
    main()
