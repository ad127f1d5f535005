"""Shared by the benchmark scripts: where the real data lives, machine facts, writing results, and the
smoke mode (``--smoke``): every script's own code path on tiny made-up data, in seconds.

Under ``--smoke`` (read from the command line when this module is imported, since the scripts bind DATA,
WORK and RESULTS when they import them) DATA is a stand-in for ``shared/data`` in the same layout (IE Tower
dev, ICDAR 2015 dev and word-train, the VPR-Bench corridor), made once from one small rendered building
under SMOKE (env ``TEXTINPLACE_SMOKE``, default ``runs/smoke``; delete it to make it again); WORK is
``SMOKE/work`` and the results go to ``SMOKE/results`` (or ``TEXTINPLACE_RESULTS``), never to
``benchmarks/results``.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SMOKE_MODE = "--smoke" in sys.argv[1:]
SMOKE = Path(os.environ.get("TEXTINPLACE_SMOKE", REPO / "runs" / "smoke")).resolve()
if SMOKE_MODE:
    DATA, WORK, RESULTS = SMOKE / "data", SMOKE / "work", SMOKE / "results"
else:
    DATA = Path(os.environ.get("TEXTINPLACE_DATA", REPO.parent / "shared" / "data"))
    WORK = Path(os.environ.get("TEXTINPLACE_WORK", REPO / "runs" / "benchmarks"))
    RESULTS = REPO / "benchmarks" / "results"
RESULTS = Path(os.environ.get("TEXTINPLACE_RESULTS", RESULTS))
SMOKE_BUILDING = SMOKE / "work" / "building-smoke-0"  # `--preset smoke` (synth_preset) names it


def floor_vote():
    """The stream settings of the floor-vote rows: the winner of ``streams.py --tune``'s grid
    (results/streams_tune.json), one frame's floor vote (``first_frame_belief``) on, not the default."""
    from textinplace.config import StreamConfig

    return StreamConfig(first_frame_belief=True, vpr_temperature=0.015, vpr_floor_floor=0.2, text_strength=8.0)


def require(path: Path) -> Path:
    """Exit with a clear message when a dataset is absent."""
    if not path.exists():
        raise SystemExit(f"{path} is absent: this benchmark needs the shared data (set TEXTINPLACE_DATA)")
    return path


def ie_tower_dataset() -> Path:
    """IE Tower dev in the evaluation layout under WORK (imported from DATA once, +-5 exclusion window)."""
    dataset = WORK / "ie-tower"
    if not (dataset / "queries").is_dir():
        from textinplace.datasets.importers import import_ie_tower

        import_ie_tower(require(DATA / "ie-tower-dev"), dataset, window=5)
    return dataset


def machine() -> dict:
    return {
        "date": datetime.date.today().isoformat(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
    }


def command() -> str:
    """The command line that reruns this benchmark: ``python benchmarks/SCRIPT.py ARGS``."""
    return " ".join(["python", f"benchmarks/{Path(sys.argv[0]).name}", *sys.argv[1:]])


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write(name: str, payload: dict, table: str) -> None:
    """Write ``results/NAME.json`` and ``results/NAME.md`` and print the table."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine(), **payload}
    (RESULTS / f"{name}.json").write_text(json.dumps(payload, indent=1))
    (RESULTS / f"{name}.md").write_text(table + "\n")
    print(table)


def taking_turns(items: list, turn: int) -> list:
    """``items`` starting with the one at ``turn`` mod their number (then the rest in order): the order of
    the ``turn``-th round when several ways are measured in turn, so that none always goes first."""
    start = turn % len(items)
    return items[start:] + items[:start]


def busy_process() -> subprocess.Popen:
    """Another process that keeps one core busy (``python -c "while True: pass"``); kill it when done."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def digit_texts_in_view(building: Path, per_query: list[dict]) -> dict:
    """Queries whose rendered ground truth (``gts/queries/<stem>.txt``) shows a legible word with a digit,
    how many of them keep a digit text after re-ranking's filters (the ceiling for "queries that keep a
    text with a digit": a word under the renderer's ``illegible_px`` is ``###``, never counted), and the
    median height (px) of their tallest such word, for those that keep one and those that do not."""
    import numpy as np

    from textinplace.evaluation.spotting import read_icdar_gt

    tallest = {}
    for p in per_query:
        heights = [
            float(np.linalg.norm(box.quad[3] - box.quad[0]) + np.linalg.norm(box.quad[2] - box.quad[1])) / 2
            for box in read_icdar_gt(building / "gts" / "queries" / f"{Path(p['query']).stem}.txt")
            if not box.dont_care and any(c.isdigit() for c in box.text)
        ]
        if heights:
            tallest[p["query"]] = (max(heights), bool(p["query_texts"]))
    kept = [h for h, keeps in tallest.values() if keeps]
    lost = [h for h, keeps in tallest.values() if not keeps]
    return {
        "queries_with_digit_in_view": len(tallest),
        "of_them_keeping_text": len(kept),
        "median_px_keeping": round(float(np.median(kept)), 1) if kept else None,
        "median_px_not_keeping": round(float(np.median(lost)), 1) if lost else None,
    }


def training_loop(args, seed: int) -> dict:
    """The ``TrainConfig`` fields every training benchmark takes from its common options (--places,
    --epochs, --augmentations, --iterations, --threads, --quiet) and its seed."""
    return {
        "places_per_batch": args.places,
        "epochs": args.epochs,
        "augmentations": args.augmentations,
        "iterations_per_epoch": args.iterations,
        "num_threads": args.threads,
        "seed": seed,
        "progress": not args.quiet,
    }


def kept_digit_texts(boxes) -> list[str]:
    """The texts of ``boxes`` (TextBox) that default re-ranking keeps from a query: read with at least
    ``RerankConfig.min_text_score`` (a bare number: ``bare_number_min_score``), normalised, through the
    digits filter (``Reranker.query_texts``)."""
    from textinplace.api import normalised_texts
    from textinplace.config import RerankConfig
    from textinplace.text.filters import digit_filter

    return digit_filter(normalised_texts(boxes, RerankConfig()))


IE_TOWER_LABELS = ("floor3", "floor4", "floor5", "floor6", "floor7", "floor8", "floor9")
IE_TOWER_LABELS += ("basement0", "basement2", "basement3", "basement4")  # IE Tower dev's 11 floors


def arguments(parser: argparse.ArgumentParser, **smoke) -> argparse.Namespace:
    """``parser``'s arguments with ``--smoke``; under it the defaults become ``smoke`` (the smallest sizes
    that still run every stage) and the stand-in data is made (once)."""
    parser.add_argument(
        "--smoke",
        action="store_true",
        help=f"run on tiny made-up data (made once under {SMOKE}); results under SMOKE/results or $TEXTINPLACE_RESULTS",
    )
    if SMOKE_MODE:
        parser.set_defaults(**smoke)
        make_smoke_data()
    return parser.parse_args()


def pose_class_options(parser: argparse.ArgumentParser) -> None:
    """``--cell-m`` and ``--heading-deg``: the classes of a rendered building (M = 3 m, alpha = 90 degrees:
    four keyframes 0.75 m apart share one); the smoke building's keyframes are 10 m apart, so under
    ``--smoke`` a class is a 30 m cell of one floor, every heading."""
    parser.add_argument("--cell-m", type=float, default=3.0, help="class cell side M (m)")
    parser.add_argument("--heading-deg", type=float, default=90.0, help="class heading range alpha (degrees)")
    if SMOKE_MODE:
        parser.set_defaults(cell_m=30.0, heading_deg=360.0)


def synth_preset(name: str):
    """A ``textinplace.synth`` preset by name; ``smoke`` is the smoke mode's building (``tiny``, keyframes
    10 m apart: 2 floors, 16 database views, ~15 queries)."""
    from textinplace.synth import resolve_config

    return (
        resolve_config("tiny", name="smoke", database_spacing_m=10.0, query_spacing_m=10.0) if name == "smoke" else name
    )


def make_smoke_data(root: Path = SMOKE) -> Path:
    """The smoke mode's data under ``root`` (made once): the building ``work/building-smoke-0`` and, made
    from its views, ``data/`` in shared/data's layout: ``icdar2015-dev`` (its 4 queries with the most legible
    words and their ground truth), ``icdar2015-word-train`` (the first 32 legible words of the queries, cropped),
    ``ie-tower-dev`` (dataset.csv: IE Tower's 11 floor labels, one video each: gallery frames 1-3 (with
    the query a training class of 4) and 12 (outside the query's +-5 window), query frame 5) and ``vpr-bench-corridor``
    (8 query and reference frames, positives within 2 frames)."""
    import numpy as np
    from PIL import Image

    from textinplace.demo import ensure_building
    from textinplace.evaluation.spotting import read_icdar_gt

    data = root / "data"
    if (data / "complete").is_file():
        return data
    building = ensure_building(root / "work" / "building-smoke-0", synth_preset("smoke"), 0)
    database, queries = (sorted((building / side).iterdir()) for side in ("database", "queries"))
    words = {
        q: [b for b in read_icdar_gt(building / "gts" / "queries" / f"{q.stem}.txt") if not b.dont_care]
        for q in queries
    }
    partial = root / "data.partial"
    shutil.rmtree(partial, ignore_errors=True)

    icdar = partial / "icdar2015-dev"
    for folder in ("images", "gts"):
        (icdar / folder).mkdir(parents=True)
    for number, query in enumerate(sorted(queries, key=lambda q: -len(words[q]))[:4], start=1):
        shutil.copyfile(query, icdar / "images" / f"img_{number}.jpg")
        shutil.copyfile(building / "gts" / "queries" / f"{query.stem}.txt", icdar / "gts" / f"gt_img_{number}.txt")

    crops = partial / "icdar2015-word-train"
    crops.mkdir()
    lines = []
    for query in queries:
        image = Image.open(query)
        for box in words[query][: 32 - len(lines)]:
            (x0, y0), (x1, y1) = box.quad.min(0), box.quad.max(0)
            name = f"word_{len(lines) + 1}.png"
            image.crop((int(x0), int(y0), int(np.ceil(x1)), int(np.ceil(y1)))).save(crops / name)
            lines.append(f'{name}, "{box.text}"')
    (crops / "gt.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")

    tower, rows = partial / "ie-tower-dev", []
    for label in IE_TOWER_LABELS:
        for frame in (1, 2, 3, 5, 12):
            path = f"processed_frames/{label}/{label}_hall_frame_{frame:06d}.jpg"
            (tower / path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(database[len(rows) % len(database)], tower / path)
            rows.append({"image_path": path, "label": label, "split": "query" if frame == 5 else "gallery"})
    with open(tower / "dataset.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, ["image_path", "label", "split", "device", "lighting", "area"])
        writer.writeheader()
        writer.writerows(rows)

    corridor = partial / "vpr-bench-corridor"
    truth = np.empty((8, 2), dtype=object)
    for i in range(8):
        for side, images in (("query", queries), ("ref", database)):
            (corridor / side).mkdir(parents=True, exist_ok=True)
            shutil.copyfile(images[i], corridor / side / f"{i:07d}.jpg")
        truth[i] = i, list(range(max(0, i - 2), min(8, i + 3)))
    np.save(corridor / "ground_truth_new.npy", truth, allow_pickle=True)

    (partial / "complete").write_text(f"made from {building}\n")
    shutil.rmtree(data, ignore_errors=True)
    partial.rename(data)
    return data
