"""The learning curve of the shared backbone's VPR head over rendered buildings (issue 13).

``ppocr`` + a BoQ head trained on the first 1, 2, 4, 8 buildings of a training set
(``textinplace synth-train``: database runs only, each building varied from its index; classes
M = 3 m x alpha = 90 degrees within one building, as train_synth.py's), validated (early stopping) on IE
Tower's floors 4, 7, B3 and tested on floors 6, 8, B0, B4 with both protocols (authors' split and +-5
own-video window), VPR only, from cached M1 features: the rows of train_ie_tower.py / train_synth.py. The
shipped ``ppocr-boq-small-ietower`` is measured on the same cache beside them; effnet GeM's numbers are
train_ie_tower.json's (not rerun: another backbone's cache).

    python benchmarks/train_buildings.py --work /work/runs/train-buildings [--sizes 1 2 4 8] [--seeds 0]
        [--rows boq-small] [--epochs 10] [--iterations 30] [--augmentations 1]
    python benchmarks/train_buildings.py --sizes 8 --rows boq            # a capacity variant
    python benchmarks/train_buildings.py --sizes 8 --rows boq --fine-tune-ie   # then IE Tower floors 3, 5, 9, B2
    python benchmarks/train_buildings.py --ship boq-small/n8 ppocr-boq-small-synth   # the best seed's weights

Runs resume (their out folders, the shared feature cache under WORK/features, the set under WORK/set).
Writes benchmarks/results/train_buildings.{json,md} (--results) with the machine, date and load average.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from common import RESULTS, SMOKE_BUILDING, WORK, arguments, command, machine, pose_class_options, training_loop
from train_ie_tower import EXCLUDE, ROWS, TEST_FLOORS, VAL_FLOORS, card_results, mean_sd, prepare, recalls
from train_ie_tower import train_config as ie_tower_config

from textinplace.config import WEIGHTS_DIR, ModelConfig
from textinplace.training import TrainConfig, load_samples, train
from textinplace.training.heads import aggregator_name, trainable_backbone
from textinplace.training.loop import val_score
from textinplace.vpr.checkpoint import load_checkpoint, save_checkpoint

SHIPPED = "ppocr-boq-small-ietower"


def train_config(args: argparse.Namespace, buildings: list[Path], row: str, seed: int) -> TrainConfig:
    overrides = dict(ROWS[row])
    aggregator = overrides.pop("aggregator", "gem")
    val = args.work / "val"
    return TrainConfig(
        source="poses",
        data=tuple(str(b) for b in buildings),
        cell_m=args.cell_m,
        heading_deg=args.heading_deg,
        out_dir=str(args.work / "runs" / f"{row}-n{len(buildings)}-s{seed}"),
        cache_dir=str(args.work / "features"),
        val_dir=str(val),
        val_exclude=str(val / EXCLUDE),
        model=ModelConfig(backbone="ppocr", aggregator=aggregator),
        **training_loop(args, seed),
        **overrides,
    )


def fine_tune_config(args: argparse.Namespace, buildings: list[Path], row: str, seed: int) -> TrainConfig:
    """The run of ``row`` on ``buildings``, trained further on IE Tower's training floors (lr 5e-5, as
    train_synth.py's synth+ie): the same validation floors pick its epoch, the same cache holds the features."""
    rendered = train_config(args, buildings, row, seed)
    start = Path(rendered.out_dir) / "best.pt"
    if not start.is_file():
        raise SystemExit(
            f"{start} is missing: train {row} on {len(buildings)} buildings first (without --fine-tune-ie)"
        )
    ie = ie_tower_config(args.work, "ppocr", row, seed, args)
    return replace(
        ie,
        out_dir=f"{rendered.out_dir}+ie",
        cache_dir=rendered.cache_dir,
        model=replace(ie.model, checkpoint=str(start)),
        lr=5e-5,
    )


def run(args: argparse.Namespace, buildings: list[Path], row: str, seed: int, val: Path, test: Path) -> dict:
    config = (fine_tune_config if args.fine_tune_ie else train_config)(args, buildings, row, seed)
    samples = load_samples(config)
    tick = time.perf_counter()
    checkpoint = train(config)
    history = [json.loads(line) for line in (Path(config.out_dir) / "history.jsonl").open()]
    seconds = [h["train_s"] for h in history if "train_s" in h]
    return {
        "row": row + ("+ie" if args.fine_tune_ie else ""),
        "buildings": len(buildings),
        "seed": seed,
        **samples.summary(),
        "checkpoint": str(checkpoint),
        "wall_s": round(time.perf_counter() - tick, 1),
        "epochs_run": len(seconds),
        "best_epoch": card_results(checkpoint)["epoch"],
        "epoch_s": round(float(np.mean(seconds)), 1) if seconds else None,
        "load_after": round(os.getloadavg()[0], 2),
        "test": recalls(config, checkpoint, val, test),
    }


def shipped_row(args: argparse.Namespace, buildings: list[Path], val: Path, test: Path) -> dict:
    """The shipped IE Tower head on the same cache (its checkpoint holds the head's spec)."""
    config = train_config(args, buildings, "boq-small", 0)
    config = replace(config, model=replace(config.model, checkpoint=SHIPPED))  # loaded by trainable_backbone
    return {"row": SHIPPED, "test": recalls(config, None, val, test)}


def effnet_gem() -> dict | None:
    path = RESULTS / "train_ie_tower.json"
    results = json.loads(path.read_text()) if path.is_file() else {}
    return results.get("effnet/gem/s0", {}).get("test")


def ship(results: dict, key: str, name: str, args: argparse.Namespace) -> Path:
    """The seed of ``key`` (ROW/nN) with the best validation score -> ``weights/NAME.pt`` + ``.json``."""
    row, size = key.split("/")
    runs = [r for r in results["runs"].values() if r["row"] == row and f"n{r['buildings']}" == size]
    chosen = max(runs, key=lambda r: val_score(r["test"]["val"]))
    buildings = sorted(args.work.glob("set/b[0-9][0-9][0-9][0-9]"))[: chosen["buildings"]]
    config = train_config(args, buildings, row, chosen["seed"])
    backbone = trainable_backbone(config)
    card = load_checkpoint(chosen["checkpoint"], backbone, aggregator_name(config))
    card.update(
        name=name,
        split={
            "train": f"{chosen['buildings']} rendered buildings (textinplace synth-train, preset demo)",
            "val_floors": sorted(VAL_FLOORS),
            "test_floors": sorted(TEST_FLOORS),
            "note": "IE Tower dev: validated on the val floors; do not evaluate on them with this head",
        },
        test={"authors": chosen["test"]["authors"], "window5": chosen["test"]["window5"]},
        selected="best validation score (mean of val R@1 and R@5) over seeds "
        + ", ".join(str(r["seed"]) for r in runs)
        + f"; seed {chosen['seed']}",
        command=command(),
    )
    path = save_checkpoint(WEIGHTS_DIR / f"{name}.pt", backbone, aggregator_name(config), card)
    (WEIGHTS_DIR / f"{name}.json").write_text(json.dumps(card, indent=1) + "\n")
    return path


def run_label(row: str) -> str:
    """The table's name for a run of ``row`` (``ROW+ie``: fine-tuned on IE Tower after the rendered set)."""
    if row.endswith("+ie"):
        return f"{row.removesuffix('+ie')} (synth, then IE Tower floors 3, 5, 9, B2)"
    return f"{row} (synth)"


def table(results: dict) -> str:
    lines = [
        "| head (training data) | buildings | images | classes | seeds | best epoch | s/epoch | val R@1 | "
        "test R@1 authors' split | test R@5 | test R@1 +-5 window | test R@5 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cells = (("val", "R@1"), ("authors", "R@1"), ("authors", "R@5"), ("window5", "R@1"), ("window5", "R@5"))
    groups: dict[tuple[str, int], list[dict]] = {}
    for result in results["runs"].values():
        groups.setdefault((result["row"], result["buildings"]), []).append(result)
    for (row, size), runs in sorted(groups.items(), key=lambda item: (item[0][0] != "boq-small", item[0])):
        tests = [r["test"] for r in runs]
        lines.append(
            f"| ppocr + {run_label(row)} | {size} | {runs[0]['images']:,} | {runs[0]['classes']:,} | {len(runs)} | "
            + ", ".join(str(r["best_epoch"]) for r in runs)
            + " | "
            + mean_sd([r["epoch_s"] for r in runs if r["epoch_s"]])
            + " | "
            + " | ".join(mean_sd([t[p][k] for t in tests]) for p, k in cells)
            + " |"
        )
    for label, test in (
        ("ppocr + " + SHIPPED + " (IE Tower floors 3, 5, 9, B2)", results.get("shipped")),
        ("effnet + GeM (training-free; train_ie_tower.json)", results.get("effnet_gem")),
    ):
        if test:
            lines.append(
                f"| {label} | - | - | - | 1 | - | - | " + " | ".join(str(round(test[p][k], 1)) for p, k in cells) + " |"
            )
    m = results.get("machine")
    if m:
        lines += [
            "",
            f"{m['date']}, {m['cores']} x {m['cpu']} cores, Python {m['python']}, one thread; load average "
            f"{m['load_before']} before, {m['load_after']} after the last run (shared with other jobs).",
        ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/work/runs/train-buildings"))
    parser.add_argument("--sizes", nargs="+", type=int, default=[1, 2, 4, 8])
    parser.add_argument("--rows", nargs="+", default=["boq-small"], choices=[r for r in ROWS if r != "gem"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--places", type=int, default=16)
    parser.add_argument("--augmentations", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--fine-tune-ie",
        action="store_true",
        help="start from each run's best checkpoint and train on IE Tower's training floors (lr 5e-5)",
    )
    parser.add_argument(
        "--ship",
        nargs=2,
        metavar=("ROW/nN", "NAME"),
        help="only copy the run of ROW on N buildings with the best validation to weights/NAME.pt",
    )
    parser.add_argument("--results", type=Path, default=RESULTS / "train_buildings.json")
    parser.add_argument("--quiet", action="store_true")
    pose_class_options(parser)
    smoke = {"work": WORK / "train-buildings", "sizes": [1]}
    args = arguments(parser, **smoke, epochs=1, places=2, augmentations=0, iterations=1)
    torch.set_num_threads(args.threads)
    results = json.loads(args.results.read_text()) if args.results.is_file() else {"runs": {}}
    if args.ship:
        print("shipped", ship(results, *args.ship, args))
        return
    from textinplace.synth.trainset import render_training_set

    load_before = round(os.getloadavg()[0], 2)
    if args.smoke and not (args.work / "set" / "b0000").exists():  # the smoke building stands in for building 0
        (args.work / "set").mkdir(parents=True, exist_ok=True)  # (a training set's building has ~270 views)
        (args.work / "set" / "b0000").symlink_to(SMOKE_BUILDING)
    render_training_set(args.work / "set", max(args.sizes), args.preset, progress=not args.quiet)
    buildings = sorted((args.work / "set").glob("b[0-9][0-9][0-9][0-9]"))
    val, test = prepare(args.work)
    if "shipped" not in results:
        results["shipped"] = shipped_row(args, buildings[:1], val, test)["test"]
    results["effnet_gem"] = effnet_gem()
    for row in args.rows:
        for size in args.sizes:
            for seed in args.seeds:
                key = f"{row}{'+ie' if args.fine_tune_ie else ''}/n{size}/s{seed}"
                results["runs"][key] = run(args, buildings[:size], row, seed, val, test)
                results["machine"] = {
                    **machine(),
                    "load_before": load_before,
                    "load_after": round(os.getloadavg()[0], 2),
                }
                args.results.write_text(json.dumps(results, indent=1))
                args.results.with_suffix(".md").write_text(table(results) + "\n")
                print(key, json.dumps(results["runs"][key]["test"]), flush=True)
    print(table(results))


if __name__ == "__main__":
    main()
