"""Streams: each query answered after the frames that precede it, against one frame alone.

    python benchmarks/streams.py [--sets ie_tower,corridor,synthetic] [--synthetic DIR] [--lengths 4,16,all]
                                  [--tune] [--sweep] [--det-side N] [--det-coarse-side N]

IE Tower dev: the stream is the query's own video's N preceding frames (1 s apart; gallery frames), or
with ``all`` every earlier frame of its video (the walk so far). Two protocols: the authors' split with
only the stream's own frames excluded, and the +-5 window, where every retrieval of a query's stream
leaves out its frames and its video's frames within +-5 of each. In both, everything learned from the
map (floor evidence, idf, carried texts) is learned without the images the query may not retrieve
(leave-out evidence, ``Reranker.without``). Query sets, each with the gallery it searches: "tune" (3, 4,
5, 7, 9, B2, B3: the training section's train and validation floors, where --tune and --sweep choose
the fusion's settings; gallery: those floors), "tune, all-floor gallery" (the same queries against all
eleven floors: where a setting that matters only across floors, such as the floor evidence, is chosen),
"test" (6, 8, B0, B4: never tuned on; gallery: those four floors only, an easier search than a real
building's), "test, all-floor gallery" (the same queries against all eleven floors) and "dev" (all
queries, all floors). Per row also the walks whose floor texts (a frame's texts that tell a floor)
voted most for another floor than the query's, their R@1, and in the JSON the texts that did so most
often in wrong streams; the streams across a ride (a frame on another floor than the query's) and
their R@1. The VPR-Bench corridor (stream: the N preceding query frames) checks the fusion does no
harm; a synthetic building rendered with --trajectories (`textinplace synth DIR --preset demo
--trajectories`) is the third set, its streams written again from its walks.csv at each length
(``all``: the walk so far, lift and stair rides included).

Rows at the first length: single frame (VPR, re-ranked) and the ablation of the fusion: floor belief
alone, carried texts alone, both (the default: the fused answer, then the frame's own ranking), both
with the fused list (every candidate on the believed floor first, the default before round 7), both
with place consistency; at the other lengths the default only. On the rendered walks, at every length,
also the default given the robot's height at each frame (a robot's odometry z or barometer, made from
the frame's floor times StreamConfig.floor_height_m plus its height_error_m: evaluate's stream_heights),
since their lift and stair rides change floor; IE Tower's and the corridor's walks stay on one floor.
Maps are the evaluation's cached maps
(the IE Tower ones are shared with benchmarks/ie_tower.py); only the fusion is recomputed per row.
--tune saves every grid point's scores (one frame and 4-frame stream R@1, both protocols), --sweep
SWEEP's settings (floor change rate, text memory, text half-life, how much one frame's VPR and texts
may say), one at a time around the chosen point, on the tune floors' whole walks against the all-floor
gallery (``--sweep-set tune-all``, since round 13; ``tune``: against the tune floors only, as before);
both on the tune floors only. --floor-signs, --bare-number-min-score, --floor-numbering, --read-policy,
--read-coarse-side, --read-coarse-first and --read-line-width set the rows' re-ranking and reading.
"""

from __future__ import annotations

import argparse
import csv
import functools
import itertools
import json
import os
from collections import Counter, defaultdict
from dataclasses import replace
from pathlib import Path

from common import DATA, WORK, arguments, command, floor_vote, kept_digit_texts, markdown_table, require, write

from textinplace.config import Config, ModelConfig, RerankConfig, StreamConfig
from textinplace.datasets.importers import import_ie_tower, import_vpr_bench
from textinplace.datasets.layout import list_images, parse_pose, read_streams, write_streams
from textinplace.evaluation.recall import read_exclusion_pairs
from textinplace.evaluation.run import evaluate
from textinplace.mapstore import MapStore
from textinplace.synth.dataset import write_walk_streams

TUNE_FLOORS, TEST_FLOORS = {3, 4, 5, 7, 9, -2, -3}, {6, 8, 0, -4}
IE_SETS = {  # --ie-sets name -> the query set's name, with the gallery it searches
    "tune": "tune floors (gallery: tune floors)",
    "tune-all": "tune floors (gallery: all 11 floors)",
    "test": "test floors (gallery: test floors only)",
    "test-all": "test floors (gallery: all 11 floors)",
    "dev": "dev, all 11 floors",
}
WINDOW = 5
ABLATION = {
    "belief alone": {"text_memory_s": 0.0},
    "carried texts alone": {"belief_weight": 0.0},
    "both (default)": {},
    "both, fused list (before round 7)": {"alternatives": "fused"},
    "both + place consistency": {"sequence_weight": 1.0},
}
HEIGHTS = "both + the robot's height"  # each frame's height from its floor (evaluate's stream_heights)
GRID = {
    "vpr_temperature": (0.01, 0.015, 0.02),
    "text_strength": (4.0, 8.0),
    "vpr_floor_floor": (0.2, 0.5),
    "belief_weight": (0.5, 1.0),
    "first_frame_belief": (False, True),
}
SWEEP = {  # each swept alone on whole walks, the others at their default (the first three no grid chose)
    "floor_change_per_s": (0.001, 0.003, 0.01, 0.03, 0.1),
    "text_memory_s": (0.0, 5.0, 10.0, 20.0, 40.0),
    "text_half_life_s": (1.0, 2.5, 5.0, 10.0, 20.0),
    "vpr_floor_floor": (0.2, 0.5, 0.7, 0.85, 0.95),  # how much one frame's VPR may say, walks being long
    "text_strength": (2.0, 4.0, 8.0, 16.0),
}


def floor_subset(full: Path, out: Path, floors: set[int], gallery: set[int] | None = None) -> Path:
    """``full`` with the queries of ``floors`` and the database images of ``gallery`` (default: the same
    floors); links, streams.csv and the exclusion CSV filtered alike."""
    if (out / "queries").is_dir():
        return out
    kept: dict[str, set[str]] = {}
    for side, side_floors in (("database", gallery or floors), ("queries", floors)):
        (out / side).mkdir(parents=True)
        kept[side] = set()
        for path in list_images(full / side):
            if parse_pose(path).floor in side_floors:
                (out / side / path.name).symlink_to(path.resolve())
                kept[side].add(path.name)
    streams = read_streams(full)
    write_streams(  # a stream is its query's own video: on the query's floor, so in the subset
        out / "streams.csv",
        [(q, [k for _, k in s.frames], s.seconds) for q, s in streams.items() if q in kept["queries"]],
    )
    names = kept["database"] | kept["queries"]
    with open(out / f"exclude_window{WINDOW}.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("query_name", "database_name"))
        writer.writerows(p for p in read_exclusion_pairs(full / f"exclude_window{WINDOW}.csv") if set(p) <= names)
    return out


def run(
    dataset: Path,
    stream: StreamConfig,
    exclude: Path | None,
    cache: Path,
    model: ModelConfig,
    rerank: RerankConfig | None = None,
    heights: bool = False,
) -> dict:
    return evaluate(
        dataset,
        Config(model=model, rerank=rerank or RerankConfig(), stream=stream),
        recall_values=(1, 5),
        exclude=exclude,
        cache_dir=cache,
        progress=True,
        stream=True,
        stream_heights=heights,
    )


@functools.cache  # one map for every IE Tower row: read once
def gallery_texts(store_dir: Path) -> dict[str, dict[int, int]]:
    """Text -> the images per floor of the map in ``store_dir`` that show it, as re-ranking keeps it."""
    shown: dict[str, Counter] = defaultdict(Counter)
    store = MapStore.open(store_dir)
    for record in store.records():
        for text in set(kept_digit_texts(record.texts)):
            shown[text][record.pose.floor] += 1
    store.close()
    return {text: dict(sorted(floors.items())) for text, floors in shown.items()}


def summary(result: dict, shown: dict[str, dict[int, int]] | None = None) -> dict:
    """The numbers a row shows; ``shown`` (:func:`gallery_texts`): the texts that told another floor are
    listed with the gallery's images per floor that show them."""
    overall = result["results"]["all"]
    at95 = {m: (c["at_95_precision"] or {}).get("answered", 0) for m, c in result["calibration"].items()}
    auc = {m: c["auc"] for m, c in result["calibration"].items()}
    pooled = sum(bool(q["query_texts"]) or bool(q["stream_support"]) for q in result["per_query"])
    told = [q["stream_correct"] for q in result["per_query"] if q["stream_telling_frames"]]
    untold = [q["stream_correct"] for q in result["per_query"] if not q["stream_telling_frames"]]
    rode = [  # streams with a frame on another floor than the query's: a lift or stair ride on the way
        q["stream_correct"]
        for q in result["per_query"]
        if any(parse_pose(frame).floor != parse_pose(q["query"]).floor for frame in q["stream_frames"])
    ]
    misled, misleading = [], Counter()  # walks whose texts voted for another floor than the query's
    for q in result["per_query"]:
        truth = parse_pose(q["query"]).floor
        others = [
            (text, voted) for texts, voted in q["stream_floor_texts"] if voted not in (None, truth) for text in texts
        ]
        if others:
            misled.append(q["stream_correct"])
            misleading.update((text, voted, truth) for text, voted in others if not q["stream_correct"])
    return {
        "queries": result["num_queries"],
        "vpr": overall["vpr"],
        "rerank": overall["rerank"],
        "rerank_stream_exclusions": overall["rerank_stream_exclusions"],
        "stream": overall["stream"],
        "queries_with_text": result["queries_with_text"],
        "stream_answers_supported_by_earlier_texts": pooled,
        "answered_at_95_precision": at95,
        "confidence_auc": auc,  # the chance a right answer is surer than a wrong one (0.5: says nothing)
        "calibration": result["calibration"],
        "fusion_ms": result["latency_ms"].get("fusion"),
        "stream_frames_read": result["stream_frames_read"],
        "streams_reading_a_floor_text": len(told),  # a frame or the query reads a text telling a floor
        "stream_R@1_reading_a_floor_text": round(100 * sum(told) / len(told), 2) if told else None,
        "stream_R@1_reading_none": round(100 * sum(untold) / len(untold), 2) if untold else None,
        "streams_across_a_ride": len(rode),
        "stream_R@1_across_a_ride": round(100 * sum(rode) / len(rode), 2) if rode else None,
        "streams_told_another_floor": len(misled),  # a frame's floor texts vote for another floor most
        "stream_R@1_told_another_floor": round(100 * sum(misled) / len(misled), 2) if misled else None,
        "texts_telling_another_floor_in_wrong_streams": [  # [text, floor voted, query's floor, walks, shown]
            [*k, n, (shown or {}).get(k[0], {})] for k, n in misleading.most_common(8)
        ],
    }


def both_protocols(dataset: Path, config: StreamConfig, cache: Path, model: ModelConfig) -> dict[str, float]:
    """One frame re-ranked and stream R@1 on ``dataset``, in the split and in the +-window protocol."""
    scores = {}
    for protocol, exclude in (("split", None), ("window", dataset / f"exclude_window{WINDOW}.csv")):
        overall = run(dataset, config, exclude, cache, model)["results"]["all"]
        scores |= {
            f"{protocol} one frame R@1": overall["rerank"]["R@1"],
            f"{protocol} stream R@1": overall["stream"]["R@1"],
        }
    return scores


def tune(dataset: Path, cache: Path, model: ModelConfig, points: int = 0) -> tuple[StreamConfig, list[dict]]:
    """The grid point with the best sum of one-frame and stream R@1 over both protocols on ``dataset``
    (ties: the first; the settings rank single frames too), and every point's scores; ``points``: the
    first that many grid points only (0: all)."""
    best, best_score, scores = StreamConfig(), -1.0, []
    grid = list(itertools.product(*GRID.values()))
    for values in grid[:points] if points else grid:
        point = dict(zip(GRID, values))
        result = both_protocols(dataset, StreamConfig(**point), cache, model)
        scores.append({**point, **result})
        print("tune", scores[-1], flush=True)
        if sum(result.values()) > best_score:
            best, best_score = StreamConfig(**point), sum(result.values())
    return best, scores


def sweep(dataset: Path, base: StreamConfig, cache: Path, model: ModelConfig, values: int = 0) -> list[dict]:
    """Each of SWEEP's settings alone over its values (the first ``values`` only; 0: all), the others
    as in ``base``: both protocols' R@1."""
    scores = []
    for name, settings in SWEEP.items():
        for value in settings[:values] if values else settings:
            scores.append(
                {
                    "setting": name,
                    "value": value,
                    **both_protocols(dataset, replace(base, **{name: value}), cache, model),
                }
            )
            print("sweep", scores[-1], flush=True)
    return scores


def ie_tower_sets(length: int | None) -> dict[str, Path]:
    """The IE Tower dev query sets (name -> dataset, named with their gallery) for streams of ``length``
    frames (None: the walk so far), imported once under WORK."""
    label = "all" if length is None else str(length)
    full = WORK / ("ie-tower-stream" if length == 4 else f"ie-tower-stream-{label}")  # 4: the older name
    if not (full / "queries").is_dir():
        import_ie_tower(require(DATA / "ie-tower-dev"), full, window=WINDOW, stream_length=length)
    every = TUNE_FLOORS | TEST_FLOORS
    return {
        IE_SETS["tune"]: floor_subset(full, WORK / f"{full.name}-tune", TUNE_FLOORS),
        IE_SETS["tune-all"]: floor_subset(full, WORK / f"{full.name}-tune-all", TUNE_FLOORS, every),
        IE_SETS["test"]: floor_subset(full, WORK / f"{full.name}-test", TEST_FLOORS),
        IE_SETS["test-all"]: floor_subset(full, WORK / f"{full.name}-test-all", TEST_FLOORS, every),
        IE_SETS["dev"]: full,
    }


def walk_set(building: Path, length: int | None) -> Path:
    """A building rendered with --trajectories with each query's stream ``length`` frames of its walk
    (None: the walk so far): the building itself at its rendered length, else a folder under WORK with
    its images linked and the streams written again from its walks.csv."""
    rendered = json.loads((building / "meta.json").read_text())["config"]["trajectory"]["stream_length"]
    if length == rendered:
        return building
    folder = WORK / f"{building.name}-stream-{'all' if length is None else length}"
    folder.mkdir(parents=True, exist_ok=True)
    for side in ("database", "queries", "stream"):
        if not (folder / side).exists():
            (folder / side).symlink_to((building / side).resolve())
    write_walk_streams(building, length, folder / "streams.csv")
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sets", default="ie_tower,corridor,synthetic")
    parser.add_argument("--synthetic", type=Path, default=None, help="a building rendered with --trajectories")
    parser.add_argument("--lengths", default="4", help="IE Tower and corridor stream lengths: numbers or all")
    parser.add_argument("--tune", action="store_true", help="choose the fusion settings on the IE Tower tune floors")
    parser.add_argument("--sweep", action="store_true", help="sweep SWEEP's settings on the tune floors' walks")
    parser.add_argument("--det-side", type=int, default=ModelConfig().det_side, help="the detector's input side")
    parser.add_argument("--det-coarse-side", type=int, default=0, help="coarse to fine reading (0: off)")
    parser.add_argument("--vpr-side", type=int, default=ModelConfig().vpr_side, help="the VPR branch's input side")
    parser.add_argument("--det-runtime", default=ModelConfig().det_runtime, help="ModelConfig.det_runtime")
    parser.add_argument("--vpr-runtime", default=ModelConfig().vpr_runtime, help="ModelConfig.vpr_runtime")
    parser.add_argument("--grid-points", type=int, default=0, help="--tune: the first N grid points (0: all)")
    parser.add_argument("--sweep-values", type=int, default=0, help="--sweep: the first N values each (0: all)")
    parser.add_argument("--floor-vote", action="store_true", help="the floor-vote settings (common.floor_vote)")
    parser.add_argument("--read-policy", default=StreamConfig().read_policy, help="StreamConfig.read_policy")
    parser.add_argument("--floor-numbering", action="store_true", help="RerankConfig.floor_numbering on")
    parser.add_argument("--read-ahead", default=StreamConfig().read_ahead, help="StreamConfig.read_ahead")
    parser.add_argument(
        "--read-coarse-side", type=int, default=StreamConfig().read_coarse_side, help="StreamConfig.read_coarse_side"
    )
    parser.add_argument(
        "--read-coarse-first",
        type=int,
        default=int(StreamConfig().read_coarse_first),
        help="StreamConfig.read_coarse_first (0: off, 1: on)",
    )
    parser.add_argument(
        "--read-line-width", type=int, default=StreamConfig().read_line_width, help="StreamConfig.read_line_width"
    )
    parser.add_argument("--floor-signs", type=float, default=RerankConfig().floor_signs, help="0: off")
    parser.add_argument(
        "--bare-number-min-score", type=float, default=RerankConfig().bare_number_min_score, help="0: as any text"
    )
    parser.add_argument(
        "--floor-signs-mirrored", type=int, default=int(RerankConfig().floor_signs_mirrored), help="0: off, 1: on"
    )
    parser.add_argument(
        "--sweep-set", default="tune-all", choices=("tune", "tune-all"), help="--sweep: the tune floors' gallery"
    )
    parser.add_argument("--ie-sets", default="tune,tune-all,test,test-all,dev", help="which IE Tower query sets")
    parser.add_argument("--name", default="streams")
    args = arguments(
        parser, sets="ie_tower,corridor", lengths="4,all", tune=True, sweep=True, grid_points=2, sweep_values=1
    )
    model = ModelConfig(
        det_side=args.det_side,
        det_coarse_side=args.det_coarse_side,
        vpr_side=args.vpr_side,
        det_runtime=args.det_runtime,
        vpr_runtime=args.vpr_runtime,
    )
    lengths = [None if v.strip() == "all" else int(v) for v in args.lengths.split(",")]
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    rows, runs, payload = [], [], {}
    base = replace(
        floor_vote() if args.floor_vote else StreamConfig(),
        read_policy=args.read_policy,
        read_ahead=args.read_ahead,
        read_coarse_side=args.read_coarse_side,
        read_coarse_first=bool(args.read_coarse_first),
        read_line_width=args.read_line_width,
    )
    rerank = RerankConfig(
        floor_numbering=args.floor_numbering,
        floor_signs=args.floor_signs,
        bare_number_min_score=args.bare_number_min_score,
        floor_signs_mirrored=bool(args.floor_signs_mirrored),
    )

    def add(set_name: str, protocol: str, length: int | None, dataset: Path, exclude: Path | None, cache: Path) -> None:
        """The rows of one set and protocol (the ablation at the first length, else the default; on the
        rendered walks, whose rides change floor, also the default with the robot's height)."""
        fusions = ABLATION if length == lengths[0] else {"both (default)": {}}
        if set_name.startswith("synthetic"):
            fusions = {**fusions, HEIGHTS: {}}
        frames = "all" if length is None else length
        for label, overrides in fusions.items():
            result = run(dataset, replace(base, **overrides), exclude, cache, model, rerank, label == HEIGHTS)
            shown = gallery_texts(cache / f"database-{model.fingerprint()}") if set_name.startswith("IE") else None
            result = summary(result, shown)
            runs.append({"set": set_name, "protocol": protocol, "length": frames, "fusion": label, **result})
            at95 = result["answered_at_95_precision"]
            rows.append(
                [
                    set_name,
                    protocol,
                    frames,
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
                    result["streams_reading_a_floor_text"],
                    f"{result['stream_R@1_reading_a_floor_text']} / {result['stream_R@1_reading_none']}",
                    f"{result['streams_told_another_floor']} ({result['stream_R@1_told_another_floor']})",
                    f"{result['streams_across_a_ride']} ({result['stream_R@1_across_a_ride']})",
                    at95.get("rerank"),
                    at95.get("stream"),
                    f"{result['confidence_auc'].get('rerank')} / {result['confidence_auc'].get('stream')}",
                    result["fusion_ms"],
                ]
            )
            print(rows[-1], flush=True)

    if "ie_tower" in args.sets:
        cache = WORK / "ie-tower" / ".textinplace"  # the maps of benchmarks/ie_tower.py
        tune_set = ie_tower_sets(4)[IE_SETS["tune"]]
        if args.tune:
            base, payload["tune_grid"] = tune(tune_set, cache, model, args.grid_points)
            print("chosen", base, flush=True)
        if args.sweep:  # on whole walks, where how fast a belief may change and texts fade matters most
            whole_walks = ie_tower_sets(None)[IE_SETS[args.sweep_set]]
            payload["sweep"] = sweep(whole_walks, base, cache, model, args.sweep_values)
        chosen = {IE_SETS[key.strip()] for key in args.ie_sets.split(",")}
        for length in lengths:
            for name, dataset in ie_tower_sets(length).items():
                if name not in chosen:
                    continue
                window = dataset / f"exclude_window{WINDOW}.csv"
                add(f"IE Tower {name}", "split", length, dataset, None, cache)
                add(f"IE Tower {name}", f"+-{WINDOW} window", length, dataset, window, cache)
    if "corridor" in args.sets:
        for length in lengths:
            corridor = WORK / ("corridor-stream" if length == 4 else f"corridor-stream-{length or 'all'}")
            if not (corridor / "queries").is_dir():
                import_vpr_bench(require(DATA / "vpr-bench-corridor"), corridor, stream_length=length)
            add("corridor", "VPR-Bench", length, corridor, None, WORK / "corridor-stream" / ".textinplace")
    if "synthetic" in args.sets and args.synthetic:
        cache = args.synthetic / ".textinplace"  # the rendered building's maps, for every length
        for length in lengths:
            add(
                f"synthetic {args.synthetic.name}",
                "trajectories",
                length,
                walk_set(args.synthetic, length),
                None,
                cache,
            )
    header = [
        "set",
        "protocol",
        "stream frames",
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
        "streams reading a floor text",
        "stream R@1: those / the others",
        "streams told another floor (their R@1)",
        "streams across a ride (their R@1)",
        "answered at 95 % precision (single)",
        "answered at 95 % precision (stream)",
        "confidence AUC: single / stream",
        "fusion ms/frame",
    ]
    payload = {
        "stream_config": vars(base),
        "rerank_config": {
            "floor_numbering": args.floor_numbering,
            "floor_signs": args.floor_signs,
            "floor_signs_mirrored": rerank.floor_signs_mirrored,
        },
        "model": model.text_settings(),
        "command": command(),
        **payload,
    }
    write(args.name, {**payload, "runs": runs}, markdown_table(header, rows) + f"\n\n`{command()}`")


if __name__ == "__main__":
    main()
