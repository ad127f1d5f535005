"""Does a trained VPR head beat training-free GeM on real floors it never saw? (IE Tower dev, issue 5)

Split by floor, so no test image (nor its floor) is trained or validated on:
  train: floors 3, 5, 9 and basement 2 (every frame; classes = 5 consecutive frames of one video)
  val:   floors 4, 7 and basement 3: their queries against their gallery (+-5 own-video exclusion). Three
         floors, because one floor alone has nothing to confuse it with, two leave R@1 near chance (50 %),
         and the training floors as distractors flatter the heads (they learn to push those images away).
  test:  floors 6, 8 and basements 0, 4: their queries against their gallery only, "same floor" positives,
         the authors' split and the +-5 own-video exclusion window (the CSV filtered to the test images).

Rows: GeM (p = 3, training-free) and the trained heads, for the ppocr and effnet backbones. Test recalls come
from cached M1 features (textinplace.training.RetrievalSet, VPR only); with --full-eval the rows that
ModelConfig can build (gem, native boq) are also run through textinplace.evaluation.evaluate, re-ranking included.

    python benchmarks/train_ie_tower.py --work /tmp/tip-train [--backbones ppocr effnet] [--rows ...] [--full-eval]

Writes benchmarks/results/train_ie_tower.{json,md} (--results); runs already trained in WORK resume.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from common import DATA, RESULTS, WORK, arguments, command, training_loop

from textinplace.config import WEIGHTS_DIR, Config, ModelConfig
from textinplace.datasets.importers import import_ie_tower
from textinplace.datasets.layout import parse_pose
from textinplace.training import FeatureCache, RetrievalSet, TrainConfig, train
from textinplace.training.heads import aggregator_name, trainable_backbone
from textinplace.training.loop import val_score
from textinplace.vpr.checkpoint import load_checkpoint, save_checkpoint

IE_TOWER = DATA / "ie-tower-dev"
TRAIN = ("floor3", "floor5", "floor9", "basement2")
VAL_FLOORS, TEST_FLOORS = {4, 7, -3}, {6, 8, 0, -4}
WINDOW = 5
EXCLUDE = f"exclude_window{WINDOW}.csv"
# name -> TrainConfig overrides; "gem" is the training-free baseline (no training run). "linear" and "conv"
# keep M1's width and start as the identity (= GeM); "linear-256" is a randomly initialised projection.
ROWS: dict[str, dict] = {
    "gem": {},
    "boq": {"head": "native", "aggregator": "boq"},
    "boq-small": {"head": "boq", "head_dim": 128, "boq_queries": 16, "boq_layers": 1, "boq_rows": 4},
    "linear": {"head": "linear"},
    "conv": {"head": "conv"},
    "linear-256": {"head": "linear", "head_dim": 256},
}


def subset(all_dir: Path, out: Path, database_floors: set[int], query_floors: set[int]) -> Path:
    """An evaluation-layout folder of symlinks to ``all_dir``'s images of the given floors, with the
    exclusion CSV filtered to them."""
    if (out / EXCLUDE).is_file():
        return out
    kept: dict[str, set[str]] = {}
    for side, floors in (("database", database_floors), ("queries", query_floors)):
        (out / side).mkdir(parents=True, exist_ok=True)
        kept[side] = set()
        for image in sorted((all_dir / side).iterdir()):
            if parse_pose(image).floor in floors:
                target = out / side / image.name
                if not target.exists():
                    os.symlink(image.resolve(), target)
                kept[side].add(image.name)
    with open(all_dir / EXCLUDE, newline="") as src, open(out / EXCLUDE, "w", newline="") as dst:
        reader, writer = csv.reader(src), csv.writer(dst)
        writer.writerow(next(reader))
        writer.writerows(r for r in reader if r[0] in kept["queries"] and r[1] in kept["database"])
    return out


def prepare(work: Path) -> tuple[Path, Path]:
    all_dir = work / "ie-tower"
    if not all_dir.is_dir():
        import_ie_tower(IE_TOWER, all_dir, window=WINDOW)
    val = subset(all_dir, work / "val", VAL_FLOORS, VAL_FLOORS)
    test = subset(all_dir, work / "test", TEST_FLOORS, TEST_FLOORS)
    return val, test


def train_config(work: Path, backbone: str, row: str, seed: int, args: argparse.Namespace) -> TrainConfig:
    overrides = dict(ROWS[row])
    aggregator = overrides.pop("aggregator", "gem")
    return TrainConfig(
        source="videos",
        data=str(IE_TOWER / "dataset.csv"),
        labels=TRAIN,
        window=WINDOW,
        out_dir=str(work / "runs" / f"{backbone}-{row}-s{seed}"),
        cache_dir=str(work / "features"),
        val_dir=str(work / "val"),
        val_exclude=str(work / "val" / EXCLUDE),
        model=ModelConfig(backbone=backbone, aggregator=aggregator),
        **training_loop(args, seed),
        **overrides,
    )


def recalls(config: TrainConfig, checkpoint: Path | None, val: Path, test: Path) -> dict:
    """VPR Recall@1/5/10 from the feature cache: validation (+-5 window) and the test floors, both protocols."""
    backbone = trainable_backbone(config)
    if checkpoint is not None:
        load_checkpoint(checkpoint, backbone, aggregator_name(config))
    cache = FeatureCache(config.cache_dir, backbone, config.model)
    branch = backbone.vpr_branch
    return {
        "val": RetrievalSet(val, cache, val / EXCLUDE).recall(branch),
        "authors": RetrievalSet(test, cache).recall(branch),
        "window5": RetrievalSet(test, cache, test / EXCLUDE).recall(branch),
        "dim": backbone.descriptor_dim,
        "params": sum(p.numel() for p in branch.parameters()),
    }


def full_eval(model: ModelConfig, test: Path, cache: Path) -> dict:
    """textinplace.evaluation.evaluate on the test floors, both protocols: VPR and re-ranked Recall@K."""
    from textinplace.evaluation.run import evaluate

    results = {}
    for name, exclude in (("authors", None), ("window5", test / EXCLUDE)):
        report = evaluate(test, Config(model=model), exclude=exclude, cache_dir=cache, progress=False)
        results[name] = {
            "vpr": report["results"]["all"]["vpr"],
            "rerank": report["results"]["all"]["rerank"],
            "latency_ms": report["latency_ms"],
        }
    return results


def run_row(work: Path, backbone: str, row: str, seed: int, args: argparse.Namespace, val: Path, test: Path) -> dict:
    """Train (except the training-free ``gem``) and measure one row for one seed."""
    config = train_config(work, backbone, row, seed, args)
    result: dict = {"backbone": backbone, "row": row, "seed": seed}
    checkpoint = None
    if row == "gem":
        config = replace(config, head="native")
    else:
        tick = time.perf_counter()
        checkpoint = train(config)
        history = [json.loads(line) for line in (Path(config.out_dir) / "history.jsonl").open()]
        seconds = [h["train_s"] for h in history if "train_s" in h]
        result.update(
            checkpoint=str(checkpoint),
            train_wall_s=round(time.perf_counter() - tick, 1),
            epochs_run=len(seconds),
            best_epoch=card_results(checkpoint)["epoch"],
            epoch_s=round(float(np.mean(seconds)), 1) if seconds else None,
        )
    result["test"] = recalls(config, checkpoint, val, test)
    if args.full_eval and config.head == "native" and seed == args.seeds[0]:
        model = replace(config.model, checkpoint=str(checkpoint) if checkpoint else None)
        result["evaluate"] = full_eval(model, test, args.eval_cache or work / "eval-cache")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path("/tmp/tip-train"))
    parser.add_argument("--backbones", nargs="+", default=["ppocr", "effnet"])
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="one run per seed (gem: the first)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--places", type=int, default=16, help="P places x 4 images per batch")
    parser.add_argument("--augmentations", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=30, help="iterations per epoch")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--full-eval", action="store_true", help="also run evaluate() where ModelConfig can")
    parser.add_argument(
        "--eval-cache",
        type=Path,
        help="maps for --full-eval/--evaluate; the whole IE Tower's cache (ie_tower.py's) holds the "
        "test floors already, and a trained head then reuses its texts (default WORK/eval-cache)",
    )
    parser.add_argument(
        "--evaluate",
        nargs="+",
        metavar="CHECKPOINT",
        help="only run these checkpoints (files or shipped names) and the GeM of both backbones "
        "through evaluate() on the test floors, re-ranking included, at each --det-sides",
    )
    parser.add_argument("--det-sides", nargs="+", type=int, default=[ModelConfig().det_side])
    parser.add_argument(
        "--ship",
        nargs=2,
        metavar=("BACKBONE/ROW", "NAME"),
        help="only copy the run of BACKBONE/ROW with the best validation (from the results file) "
        "to textinplace/weights/NAME.pt",
    )
    parser.add_argument(
        "--results",
        type=Path,
        default=RESULTS / "train_ie_tower.json",
        help="results file, read first so runs accumulate; the table goes beside it (.md)",
    )
    parser.add_argument("--quiet", action="store_true")
    smoke = {"work": WORK / "train-ie-tower", "backbones": ["effnet"], "rows": ["gem", "boq-small"], "seeds": [0]}
    args = arguments(
        parser, **smoke, epochs=1, places=2, augmentations=0, iterations=1, full_eval=True, det_sides=[320]
    )
    if not IE_TOWER.is_dir():
        raise SystemExit(f"{IE_TOWER} not found: this benchmark needs the IE Tower dev copy in shared/data")
    torch.set_num_threads(args.threads)
    work = args.work
    val, test = prepare(work)
    results_path = args.results
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    if args.ship:  # from the runs already in the results file; nothing is trained
        print("shipped", ship(results, *args.ship, args))
        return
    if args.evaluate:
        evaluate_checkpoints(results, args, test)
        results_path.write_text(json.dumps(results, indent=1))
        results_path.with_suffix(".md").write_text(tables(results) + "\n")
        print(tables(results))
        return
    for backbone in args.backbones:
        for row in args.rows:
            for seed in args.seeds[:1] if row == "gem" else args.seeds:
                result = run_row(work, backbone, row, seed, args, val, test)
                results[f"{backbone}/{row}/s{seed}"] = result
                results_path.write_text(json.dumps(results, indent=1))
                print(f"{backbone}/{row}/s{seed}", json.dumps(result["test"]), flush=True)
    table = tables(results)
    results_path.with_suffix(".md").write_text(table + "\n")
    print(table)


def evaluate_checkpoints(results: dict, args: argparse.Namespace, test: Path) -> None:
    """``results["evaluate"][label]``: VPR and re-ranked recalls on the test floors for GeM (both backbones)
    and each checkpoint of ``args.evaluate``, at each detector side."""
    from textinplace.vpr.checkpoint import resolve_checkpoint

    cache = args.eval_cache or args.work / "eval-cache"
    models = [ModelConfig(backbone=b) for b in ("effnet", "ppocr")]
    for name in args.evaluate:
        card = torch.load(resolve_checkpoint(name), map_location="cpu", weights_only=True)
        models.append(ModelConfig(backbone=card["backbone"], aggregator=card["aggregator"], checkpoint=name))
    for model in models:
        for side in args.det_sides:
            label = f"{model.backbone}/{Path(model.checkpoint).stem if model.checkpoint else 'gem'}/det{side}"
            results.setdefault("evaluate", {})[label] = full_eval(replace(model, det_side=side), test, cache)
            print(label, json.dumps({k: v["rerank"] for k, v in results["evaluate"][label].items()}), flush=True)


def ship(results: dict, row_key: str, name: str, args: argparse.Namespace) -> Path:
    """The seed of ``row_key`` with the best validation score (never the test) -> ``weights/NAME.pt`` + ``.json``,
    its card completed with the split and the test recalls."""
    runs = [r for r in results.values() if f"{r['backbone']}/{r['row']}" == row_key and "checkpoint" in r]
    chosen = max(runs, key=lambda r: val_score(r["test"]["val"]))
    config = train_config(args.work, chosen["backbone"], chosen["row"], chosen["seed"], args)
    backbone = trainable_backbone(config)
    card = load_checkpoint(chosen["checkpoint"], backbone, aggregator_name(config))
    card.update(
        name=name,
        split={
            "train": list(TRAIN),
            "val_floors": sorted(VAL_FLOORS),
            "test_floors": sorted(TEST_FLOORS),
            "note": "IE Tower dev: do not evaluate on the train or val floors with this head",
        },
        test={
            "authors": chosen["test"]["authors"],
            "window5": chosen["test"]["window5"],
            "gem_baseline": next(
                r["test"] for r in results.values() if r["backbone"] == chosen["backbone"] and r["row"] == "gem"
            ),
        },
        selected="best validation score (mean of val R@1 and R@5) over seeds "
        + ", ".join(str(r["seed"]) for r in runs)
        + f"; seed {chosen['seed']}",
        command=command(),
    )
    path = save_checkpoint(WEIGHTS_DIR / f"{name}.pt", backbone, aggregator_name(config), card)
    (WEIGHTS_DIR / f"{name}.json").write_text(json.dumps(card, indent=1) + "\n")
    return path


def card_results(checkpoint: Path) -> dict:
    return torch.load(checkpoint, map_location="cpu", weights_only=True)["card"]["results"]


def mean_sd(values: list[float]) -> str:
    return f"{np.mean(values):.1f}" if len(values) == 1 else f"{np.mean(values):.1f} ± {np.std(values):.1f}"


def tables(results: dict) -> str:
    """Markdown: one line per (backbone, row) with mean ± sd over seeds of the VPR recalls, then the rows
    run through ``evaluate`` (--full-eval) with and without re-ranking."""
    lines = [
        "| backbone | head | dim | params | seeds | best epoch | s/epoch | val R@1 | test R@1 authors' split | "
        "test R@5 | test R@1 +-5 window | test R@5 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple[str, str], list[dict]] = {}
    for key, result in results.items():
        if key != "evaluate":
            groups.setdefault((result["backbone"], result["row"]), []).append(result)
    for (backbone, row), runs in groups.items():
        tests = [r["test"] for r in runs]
        cells = [
            mean_sd([t[p][k] for t in tests])
            for p, k in (("val", "R@1"), ("authors", "R@1"), ("authors", "R@5"), ("window5", "R@1"), ("window5", "R@5"))
        ]
        best = ", ".join(str(r["best_epoch"]) for r in runs) if "best_epoch" in runs[0] else "-"
        seconds = mean_sd([r["epoch_s"] for r in runs if r.get("epoch_s")]) if "epoch_s" in runs[0] else "-"
        lines.append(
            f"| {backbone} | {row} | {tests[0]['dim']} | {tests[0]['params']:,} | {len(runs)} | {best} | "
            f"{seconds} | " + " | ".join(cells) + " |"
        )
    evaluated = {
        f"{r['backbone']}/{r['row']}/s{r['seed']}": r["evaluate"]
        for k, r in results.items()
        if k != "evaluate" and "evaluate" in r
    }
    evaluated.update(results.get("evaluate", {}))
    if evaluated:
        lines += [
            "",
            "| configuration | split VPR R@1 | split re-ranked R@1 | split re-ranked R@5 | "
            "window VPR R@1 | window re-ranked R@1 | window re-ranked R@5 |",
            "|---|---|---|---|---|---|---|",
        ]
        for label, e in evaluated.items():
            a, w = e["authors"], e["window5"]
            lines.append(
                f"| {label} | {a['vpr']['R@1']} | {a['rerank']['R@1']} | {a['rerank']['R@5']} | "
                f"{w['vpr']['R@1']} | {w['rerank']['R@1']} | {w['rerank']['R@5']} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
