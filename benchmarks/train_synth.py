"""Train the VPR head on a synthetic building (textinplace.synth), test on IE Tower's held-out real floors.

The building uses seed 7 (the benchmarks use seed 0) and the "demo" preset with database keyframes every
0.75 m. Its poses make CosPlace-style classes; with four 90-degree views per keyframe and a random yaw, a
class of M = 2 m and alpha = 30 degrees holds about one image, so the classes here are M = 3 m and
alpha = 90 degrees (min 4 images). Validation and test are train_ie_tower.py's real floors (val: 4, 7, B3;
test: 6, 8, B0, B4), so the rows compare directly with its table. Two rows per seed:

  synth:           trained on the synthetic building only (sim -> real)
  synth+ie:        started from the synth checkpoint, then trained on IE Tower's training floors (lr 5e-5)

    python benchmarks/train_synth.py --work /tmp/tip-train [--backbone ppocr] [--row boq-small] [--seeds 0 1 2]

Needs a headless OpenGL context for rendering (see shared/docs/ENVIRONMENT.md); writes WORK/synth_results.json.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch
from common import SMOKE_BUILDING, WORK, arguments, pose_class_options, training_loop
from train_ie_tower import EXCLUDE, ROWS, mean_sd, prepare, recalls, train_config

from textinplace.config import ModelConfig
from textinplace.training import TrainConfig, pose_samples, train

BUILDING_SEED = 7
DATABASE_SPACING_M = 0.75


def building(work: Path) -> Path:
    from textinplace.synth import generate, resolve_config

    out = work / f"synth-demo-seed{BUILDING_SEED}"
    if not (out / "meta.json").is_file():
        generate(out, resolve_config("demo", database_spacing_m=DATABASE_SPACING_M), seed=BUILDING_SEED)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/tip-train"))
    parser.add_argument("--backbone", default="ppocr")
    parser.add_argument("--row", default="boq-small", choices=[r for r in ROWS if r != "gem"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--places", type=int, default=16)
    parser.add_argument("--augmentations", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--building", type=Path, help="a rendered building (default: WORK/synth-demo-seed7, rendered)")
    pose_class_options(parser)
    smoke = {"work": WORK / "train-synth", "building": SMOKE_BUILDING, "backbone": "effnet", "seeds": [0]}
    args = arguments(parser, **smoke, epochs=1, places=2, augmentations=0, iterations=1)
    torch.set_num_threads(args.threads)
    work = args.work
    val, test = prepare(work)
    synth = args.building or building(work)
    print(
        "synthetic classes:",
        pose_samples(synth, cell_m=args.cell_m, heading_deg=args.heading_deg).summary(),
        flush=True,
    )
    overrides = dict(ROWS[args.row])
    aggregator = overrides.pop("aggregator", "gem")
    results = {}
    for seed in args.seeds:
        on_synth = TrainConfig(
            source="poses",
            data=str(synth),
            cell_m=args.cell_m,
            heading_deg=args.heading_deg,
            out_dir=str(work / "runs" / f"synth-{args.backbone}-{args.row}-s{seed}"),
            cache_dir=str(work / "features"),
            val_dir=str(val),
            val_exclude=str(val / EXCLUDE),
            model=ModelConfig(backbone=args.backbone, aggregator=aggregator),
            **training_loop(args, seed),
            **overrides,
        )
        pretrained = train(on_synth)
        results[f"synth/s{seed}"] = recalls(on_synth, pretrained, val, test)
        ie = train_config(work, args.backbone, args.row, seed, args)
        fine_tuned = replace(
            ie,
            out_dir=str(work / "runs" / f"synth+ie-{args.backbone}-{args.row}-s{seed}"),
            model=replace(ie.model, checkpoint=str(pretrained)),
            lr=5e-5,
        )  # the paper's fine-tuning lr
        results[f"synth+ie/s{seed}"] = recalls(fine_tuned, train(fine_tuned), val, test)
        for key in (f"synth/s{seed}", f"synth+ie/s{seed}"):
            print(key, json.dumps(results[key]), flush=True)
        (work / "synth_results.json").write_text(json.dumps(results, indent=1))
    for name in ("synth", "synth+ie"):
        runs = [v for k, v in results.items() if k.split("/")[0] == name]
        cells = [
            mean_sd([r[p][k] for r in runs])
            for p, k in (("val", "R@1"), ("authors", "R@1"), ("authors", "R@5"), ("window5", "R@1"), ("window5", "R@5"))
        ]
        print(f"| {args.backbone} | {args.row} ({name}) | {len(runs)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
