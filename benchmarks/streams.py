"""Streams (issue 10): each query answered after the frames that precede it, against one frame alone.

    python benchmarks/streams.py [--sets ie_tower,corridor,synthetic] [--synthetic DIR] [--tune]
                                  [--det-side N] [--det-coarse-side N]

IE Tower dev: the stream is the query's own video's 4 preceding frames (1 s apart; gallery frames). Two
protocols: the authors' split with only the stream's own frames excluded, and the +-5 window, where
every retrieval of a query's stream leaves out its video's frames within [f-9, f+5]. Floors: "tune"
(3, 4, 5, 7, 9, B2, B3: the training section's train and validation floors, where --tune chooses the
fusion's settings), "test" (6, 8, B0, B4: never tuned on) and "dev" (all). The VPR-Bench corridor
(stream: the 4 preceding query frames) checks the fusion does no harm; a synthetic building rendered
with --trajectories (`textinplace synth DIR --preset demo --trajectories`) is the third set.

Rows: single frame (VPR, re-ranked) and the ablation of the fusion: floor belief alone, carried texts
alone, both (the default: the fused answer, then the frame's own ranking), both with the fused list
(every candidate on the believed floor first, the default before round 7), both with place
consistency. Maps are the evaluation's cached maps (the IE Tower ones are shared with
benchmarks/ie_tower.py); only the fusion is recomputed per row.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
from dataclasses import replace
from pathlib import Path

from common import DATA, WORK, markdown_table, require, write

from textinplace.config import Config, ModelConfig, StreamConfig
from textinplace.datasets.importers import import_ie_tower, import_vpr_bench
from textinplace.datasets.layout import list_images, parse_pose, read_streams, write_streams
from textinplace.evaluation.recall import read_exclusion_pairs
from textinplace.evaluation.run import evaluate

TUNE_FLOORS, TEST_FLOORS = {3, 4, 5, 7, 9, -2, -3}, {6, 8, 0, -4}
WINDOW = 5
ABLATION = {
    "belief alone": {"text_memory_s": 0.0},
    "carried texts alone": {"belief_weight": 0.0},
    "both (default)": {},
    "both, fused list (before round 7)": {"alternatives": "fused"},
    "both + place consistency": {"sequence_weight": 1.0},
}
GRID = {
    "vpr_temperature": (0.01, 0.02, 0.05),
    "text_strength": (4.0, 8.0),
    "vpr_floor_floor": (0.2, 0.5),
    "belief_weight": (0.5, 1.0),
}


def floor_subset(full: Path, out: Path, floors: set[int]) -> Path:
    """``full`` restricted to ``floors`` (links; streams.csv and the exclusion CSV filtered alike)."""
    if (out / "queries").is_dir():
        return out
    kept: dict[str, set[str]] = {}
    for side in ("database", "queries"):
        (out / side).mkdir(parents=True)
        kept[side] = set()
        for path in list_images(full / side):
            if parse_pose(path).floor in floors:
                (out / side / path.name).symlink_to(path.resolve())
                kept[side].add(path.name)
    streams = read_streams(full)
    write_streams(
        out / "streams.csv",
        [(q, [k for _, k in s.frames], s.seconds) for q, s in streams.items() if q in kept["queries"]],
    )
    names = kept["database"] | kept["queries"]
    with open(out / f"exclude_window{WINDOW}.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("query_name", "database_name"))
        writer.writerows(p for p in read_exclusion_pairs(full / f"exclude_window{WINDOW}.csv") if set(p) <= names)
    return out


def run(dataset: Path, stream: StreamConfig, exclude: Path | None, cache: Path, model: ModelConfig) -> dict:
    return evaluate(
        dataset,
        Config(model=model, stream=stream),
        recall_values=(1, 5),
        exclude=exclude,
        cache_dir=cache,
        progress=True,
        stream=True,
    )


def summary(result: dict) -> dict:
    """The numbers a row shows."""
    overall = result["results"]["all"]
    at95 = {m: (c["at_95_precision"] or {}).get("answered", 0) for m, c in result["calibration"].items()}
    pooled = sum(bool(q["query_texts"]) or bool(q["stream_support"]) for q in result["per_query"])
    return {
        "queries": result["num_queries"],
        "vpr": overall["vpr"],
        "rerank": overall["rerank"],
        "rerank_stream_exclusions": overall["rerank_stream_exclusions"],
        "stream": overall["stream"],
        "queries_with_text": result["queries_with_text"],
        "stream_answers_supported_by_earlier_texts": pooled,
        "answered_at_95_precision": at95,
        "calibration": result["calibration"],
        "fusion_ms": result["latency_ms"].get("fusion"),
    }


def tune(dataset: Path, exclude: Path, cache: Path, model: ModelConfig) -> StreamConfig:
    """The grid point with the best sum of stream R@1 over both protocols on ``dataset`` (ties: the first)."""
    best, best_score = StreamConfig(), -1.0
    for values in itertools.product(*GRID.values()):
        config = StreamConfig(**dict(zip(GRID, values)))
        scores = [run(dataset, config, e, cache, model)["results"]["all"]["stream"]["R@1"] for e in (None, exclude)]
        print("tune", dict(zip(GRID, values)), scores, flush=True)
        if sum(scores) > best_score:
            best, best_score = config, sum(scores)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sets", default="ie_tower,corridor,synthetic")
    parser.add_argument("--synthetic", type=Path, default=None, help="a building rendered with --trajectories")
    parser.add_argument("--tune", action="store_true", help="choose the fusion settings on the IE Tower tune floors")
    parser.add_argument("--det-side", type=int, default=ModelConfig().det_side, help="the detector's input side")
    parser.add_argument("--det-coarse-side", type=int, default=0, help="coarse to fine reading (0: off)")
    parser.add_argument("--name", default="streams")
    args = parser.parse_args()
    model = ModelConfig(det_side=args.det_side, det_coarse_side=args.det_coarse_side)
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    rows, runs = [], []
    base = StreamConfig()

    def add(set_name: str, protocol: str, dataset: Path, exclude: Path | None, cache: Path) -> None:
        for label, overrides in ABLATION.items():
            result = summary(run(dataset, replace(base, **overrides), exclude, cache, model))
            runs.append({"set": set_name, "protocol": protocol, "fusion": label, **result})
            at95 = result["answered_at_95_precision"]
            rows.append(
                [
                    set_name,
                    protocol,
                    result["queries"],
                    label,
                    result["vpr"]["R@1"],
                    result["rerank"]["R@1"],
                    result["rerank"]["R@5"],
                    result["rerank_stream_exclusions"]["R@1"],
                    result["stream"]["R@1"],
                    result["stream"]["R@5"],
                    result["queries_with_text"],
                    result["stream_answers_supported_by_earlier_texts"],
                    at95.get("rerank"),
                    at95.get("stream"),
                    result["fusion_ms"],
                ]
            )
            print(rows[-1], flush=True)

    if "ie_tower" in args.sets:
        source = require(DATA / "ie-tower-dev")
        full = WORK / "ie-tower-stream"
        if not (full / "queries").is_dir():
            import_ie_tower(source, full, window=WINDOW, stream_length=4)
        cache = WORK / "ie-tower" / ".textinplace"  # the maps of benchmarks/ie_tower.py
        subsets = {
            "tune": floor_subset(full, WORK / "ie-tower-stream-tune", TUNE_FLOORS),
            "test": floor_subset(full, WORK / "ie-tower-stream-test", TEST_FLOORS),
            "dev": full,
        }
        if args.tune:
            base = tune(subsets["tune"], subsets["tune"] / f"exclude_window{WINDOW}.csv", cache, model)
            print("chosen", base, flush=True)
        for name, dataset in subsets.items():
            add(f"IE Tower {name}", "split", dataset, None, cache)
            add(f"IE Tower {name}", f"+-{WINDOW} window", dataset, dataset / f"exclude_window{WINDOW}.csv", cache)
    if "corridor" in args.sets:
        corridor = WORK / "corridor-stream"
        if not (corridor / "queries").is_dir():
            import_vpr_bench(require(DATA / "vpr-bench-corridor"), corridor, stream_length=4)
        add("corridor", "VPR-Bench", corridor, None, corridor / ".textinplace")
    if "synthetic" in args.sets and args.synthetic:
        add(f"synthetic {args.synthetic.name}", "trajectories", args.synthetic, None, args.synthetic / ".textinplace")
    header = [
        "set",
        "protocol",
        "queries",
        "fusion",
        "VPR R@1",
        "one frame re-ranked R@1",
        "one frame re-ranked R@5",
        "one frame, stream's exclusions R@1",
        "stream R@1",
        "stream R@5",
        "queries with text",
        "answers with earlier texts",
        "answered at 95 % precision (single)",
        "answered at 95 % precision (stream)",
        "fusion ms/frame",
    ]
    payload = {"stream_config": vars(base), "model": model.text_settings(), "runs": runs}
    write(args.name, payload, markdown_table(header, rows))


if __name__ == "__main__":
    main()
