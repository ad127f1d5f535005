"""``python -m textinplace.synth OUT [--preset demo] [--seed 0] [--trajectories] [--overwrite]``: render a
synthetic dataset."""

from __future__ import annotations

import argparse

from textinplace.synth.config import PRESETS, with_trajectories
from textinplace.synth.dataset import generate


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m textinplace.synth", description=__doc__)
    parser.add_argument("out_dir", help="folder to create (database/, queries/, gts/, counts.csv, meta.json)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="demo")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--trajectories", action="store_true", help="walk the query run (stream/, streams.csv)")
    parser.add_argument("--overwrite", action="store_true", help="replace out_dir if it holds files")
    args = parser.parse_args(argv)
    preset = with_trajectories(args.preset) if args.trajectories else args.preset
    generate(args.out_dir, preset=preset, seed=args.seed, overwrite=args.overwrite)


if __name__ == "__main__":
    main()
