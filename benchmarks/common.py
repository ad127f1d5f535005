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
