"""Shared by the benchmark scripts: where the real data lives, machine facts, writing results."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("TEXTINPLACE_DATA", REPO.parent / "shared" / "data"))
RESULTS = REPO / "benchmarks" / "results"
WORK = Path(os.environ.get("TEXTINPLACE_WORK", REPO / "runs" / "benchmarks"))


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
    ``RerankConfig.min_text_score``, normalised, through the digits filter (``Reranker.query_texts``)."""
    from textinplace.api import normalised_texts
    from textinplace.config import RerankConfig
    from textinplace.text.filters import digit_filter

    return digit_filter(normalised_texts(boxes, RerankConfig()))
