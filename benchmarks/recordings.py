"""Recordings in and out (issue 23): import speed, and a bag localised as a stream vs eval --stream.

A run's frames (drawn test scenes with --smoke; IE Tower dev's real 1280x720 frames otherwise) are written
as ROS 2 bags (MCAP): a mapping bag (IE Tower: the gallery frames) and a query bag (the query frames), each
frame with an odometry pose. IE Tower has no poses: frame i of video v is put at x = i m, y = 100 v m,
z = 3.5 m x its floor, 1 s apart, videos 1000 s apart, so that with a 10^6 m threshold "correct" means
"same floor" (the dataset authors' rule).

1. import speed: ``import rosbag`` (bag read, image decode, frame selection, JPEG writing) over the mapping
   bag, as a share of building the map from the imported images (``build_map``, models loaded);
2. the query bag localised as one stream (``localize MAP BAG --stream``: a pause of more than 100 s, a new
   video, starts the stream over) against ``eval --stream`` on the same frames read from folders, each
   query's stream all the query frames before it in its video (written as PNG: the pixels the bag stream
   decoded). Both sides use no exclusions, so a query's
   own video's gallery frames (1 s away) are in the map: the easy protocol, not the +-5 window's.

Run: ``python benchmarks/recordings.py --smoke`` (seconds) or ``python benchmarks/recordings.py [--every-video N]``;
``--blur`` measures the blur threshold on real frames.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
from common import DATA, REPO, WORK, command, markdown_table, require, write

FLOOR_M = 3.5
VIDEO_GAP_S = 1000.0
RESET_GAP_S = 100.0
THRESHOLD_M = 1e6  # same floor is correct


def body_pose(x: float, y: float, z: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose


def smoke_frames(jitter: int, start: float) -> list:
    """Drawn scenes (tests/scenes.py): three places on floors 1 and 2, 30 m apart, 1 s apart."""
    sys.path.insert(0, str(REPO / "tests"))
    from scenes import draw_place

    return [
        (start + k, draw_place(place, floor, jitter), body_pose(30.0 * place, 0.0, FLOOR_M * floor))
        for k, (floor, place) in enumerate((f, p) for f in (1, 2) for p in range(3))
    ]


def ie_tower_frames(split: str, every_video: int):
    """IE Tower dev's ``split`` rows of every ``every_video``-th video (by name), video by video in frame
    order, decoded one at a time."""
    from textinplace.datasets.importers import floor_from_label, video_and_frame
    from textinplace.images import load_image

    root = require(DATA / "ie-tower-dev")
    with open(root / "dataset.csv", newline="", encoding="utf-8-sig") as handle:
        rows = list(csv.DictReader(handle))
    names = sorted({video_and_frame(r["image_path"])[0] for r in rows})[::every_video]
    number = {name: i for i, name in enumerate(names)}
    chosen = []
    for row in rows:
        video, frame = video_and_frame(row["image_path"])
        if row["split"] == split and video in number:
            chosen.append((number[video], frame, floor_from_label(row["label"]), root / row["image_path"]))
    for v, frame, floor, path in sorted(chosen):
        yield v * VIDEO_GAP_S + frame, load_image(path), body_pose(float(frame), 100.0 * v, FLOOR_M * floor)


def measure(mapping, queries, work: Path, smoke: bool) -> dict:
    """Write both bags (JPEG CompressedImage for real frames), import, map, localise, evaluate; the figures."""
    from textinplace.api import Localizer, build_map
    from textinplace.config import Config
    from textinplace.evaluation.recording import localize_recording
    from textinplace.evaluation.run import evaluate
    from textinplace.recordings.bags import read_bag, write_bag
    from textinplace.recordings.runs import write_run
    from textinplace.recordings.selection import FloorRule, SelectionConfig

    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    config = Config()
    floors = FloorRule(floor_height_m=FLOOR_M, floor_zero_m=0.0)
    every = SelectionConfig(every_m=0.0, every_deg=0.0, blur_threshold=0.0)  # IE Tower: each frame is a place
    selection = SelectionConfig() if smoke else every
    tick = time.perf_counter()
    map_bag = write_bag(work / "mapping.mcap", mapping, compressed=not smoke)
    query_bag = write_bag(work / "query.mcap", queries, compressed=not smoke)
    bags_s = time.perf_counter() - tick
    tick = time.perf_counter()
    imported = write_run(
        read_bag(map_bag, "/camera/image_raw", "/odom"), work / "mapped", "mapping", "database", selection, floors
    )
    import_s = time.perf_counter() - tick
    dataset = work / "dataset"
    cache = dataset / ".textinplace"
    map_dir = cache / f"database-{config.model.fingerprint()}"  # where eval looks for the database's map
    tick = time.perf_counter()
    store = build_map(work / "mapped" / "database", map_dir, config.model, progress=not smoke)
    build_s = time.perf_counter() - tick
    store.close()

    tick = time.perf_counter()
    frames = read_bag(query_bag, "/camera/image_raw", "/odom")
    localizer = Localizer(map_dir)
    run = localize_recording(
        localizer,
        frames,
        work / "answers.mcap",
        floors,
        threshold_m=THRESHOLD_M,
        reset_gap_s=RESET_GAP_S,
        floor_height_m=FLOOR_M,
    )
    stream_s = time.perf_counter() - tick
    frames = read_bag(query_bag, "/camera/image_raw", "/odom")
    write_run(  # lossless: eval reads the very pixels the bag stream decoded
        frames, work / "queried", "query", "queries", every, floors, 10_000, RESET_GAP_S, suffix=".png"
    )
    (dataset / "database").symlink_to(work / "mapped" / "database")
    (dataset / "queries").symlink_to(work / "queried" / "queries")
    (dataset / "streams.csv").symlink_to(work / "queried" / "streams.csv")
    tick = time.perf_counter()
    folder = evaluate(dataset, config, THRESHOLD_M, (1,), cache_dir=cache, progress=not smoke, stream=True)
    eval_s = time.perf_counter() - tick
    overall = folder["results"]["all"]
    from_folder = {Path(q["query"]).stem.split("@")[5]: q["stream_correct"] for q in folder["per_query"]}
    disagree = [
        a["name"] for i, a in enumerate(run["answers"]) if from_folder.get(f"{i:06d}_{a['name']}") != a["correct"]
    ]
    return {
        "database_frames": imported["selection"]["frames"],
        "database_kept": imported["selection"]["kept"],
        "queries": run["answered"],
        "answers_written": run["messages"],
        "write_bags_s": round(bags_s, 2),
        "import_s": round(import_s, 2),
        "build_map_s": round(build_s, 2),
        "import_share_of_build_pct": round(100.0 * import_s / build_s, 1),
        "bag_stream_s": round(stream_s, 2),
        "eval_stream_s": round(eval_s, 2),
        "bag_stream_r1": run["recall_at_1"],
        "bag_stream_floor_accuracy": run["floor_accuracy"],
        "eval_stream_r1": overall["stream"]["R@1"],
        "eval_single_frame_r1": overall["rerank"]["R@1"],
        "queries_scored_differently": disagree,
        "r1_difference_queries": round(abs(run["recall_at_1"] - overall["stream"]["R@1"]) * run["answered"] / 100.0, 2),
    }


def blur_thresholds(count: int = 150, seed: int = 0) -> dict:
    """The share of real frames, and of the same frames motion-blurred, under each threshold."""
    import random

    import cv2

    from textinplace.images import load_image
    from textinplace.recordings.selection import blur_score

    paths = sorted((require(DATA / "ie-tower-dev") / "processed_frames").glob("*/*.jpg"))
    paths = random.Random(seed).sample(paths, min(count, len(paths)))
    kernels = {n: np.pad(np.full((1, n), 1.0 / n), ((n // 2, n // 2), (0, 0))) for n in (9, 15, 25)}
    scores = {"sharp": []} | {f"motion {n} px": [] for n in kernels}
    for path in paths:
        image = load_image(path)
        scores["sharp"].append(blur_score(image))
        for n, kernel in kernels.items():
            scores[f"motion {n} px"].append(blur_score(cv2.filter2D(image, -1, kernel)))
    return {
        name: {str(t): round(100.0 * float(np.mean(np.array(values) < t)), 1) for t in (30, 50, 100)}
        for name, values in scores.items()
    } | {"frames": len(paths)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--smoke", action="store_true", help="drawn scenes, seconds: checks the script runs")
    parser.add_argument("--every-video", type=int, default=1, help="IE Tower: every Nth video (by name) only")
    parser.add_argument("--blur", action="store_true", help="measure the blur threshold on real frames")
    parser.add_argument("--name", default=None, help="results file name (default recordings[_smoke|_blur])")
    args = parser.parse_args()
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    load = os.getloadavg()[0]
    if args.blur:
        result = blur_thresholds()
        header = ["frames", *result["sharp"]]
        rows = [[name, *values.values()] for name, values in result.items() if name != "frames"]
        table = f"% of {result['frames']} IE Tower dev frames under each variance-of-Laplacian threshold (640 px)\n\n"
        write(args.name or "recordings_blur", result, table + markdown_table(header, rows) + f"\n\n`{command()}`")
        return
    if args.smoke:
        mapping, queries = smoke_frames(0, 100.0), smoke_frames(6, 2000.0)
    else:
        mapping, queries = ie_tower_frames("gallery", args.every_video), ie_tower_frames("query", args.every_video)
    result = measure(mapping, queries, WORK / ("recordings-smoke" if args.smoke else "recordings"), args.smoke)
    result |= {"every_video": args.every_video, "smoke": args.smoke, "load_average_start": round(load, 2)}
    result["load_average_end"] = round(os.getloadavg()[0], 2)
    rows = [[key, value] for key, value in result.items()]
    table = markdown_table(["measure", "value"], rows) + f"\n\n`{command()}`"
    write(args.name or ("recordings_smoke" if args.smoke else "recordings"), result, table)


if __name__ == "__main__":
    main()
