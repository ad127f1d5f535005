"""Indexing throughput of the default configuration, side by side, on an idle machine and beside a busy
process (issue 12's target: 5 images per second). Three schemes, each one thread per network:

  in turn        one process, the VPR and text branches one after the other (the scheme before issue 12)
  side by side   one process, the text branch in a second thread beside the VPR branch
  N processes    one extraction process per core (the default for 64 images or more), branches in turn

    python benchmarks/indexing.py [--images 96] [--rounds 2] [--workers 2]

Indexes the first N database images of IE Tower dev (1280x720, imported under TEXTINPLACE_WORK) into a
fresh map per run, timed from the call to the last record written (the worker processes' start
included). The configurations take turns within each round (alternating which goes first); the busy
phase adds one process that keeps a core busy (``python -c "while True: pass"``). The load average
before each run is recorded: other work on the machine inflates every figure.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from common import arguments, busy_process, command, ie_tower_dataset, markdown_table, write

from textinplace.api import Extractor, image_entries, index_images
from textinplace.config import ModelConfig
from textinplace.mapstore import MapStore


def images_per_second(extractor: Extractor, workers: int, entries: list) -> float:
    """Index ``entries`` into a fresh map with ``extractor`` (or ``workers`` processes of its model)."""
    with tempfile.TemporaryDirectory() as folder:
        store = MapStore.create(Path(folder) / "map", extractor.model, extractor.descriptor_dim)
        start = time.perf_counter()
        index_images(store, extractor, entries, progress=False, workers=workers)
        seconds = time.perf_counter() - start
        assert len(store) == len(entries)
        store.close()
    return len(entries) / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="processes of the third scheme")
    parser.add_argument("--name", default="indexing")
    args = arguments(parser, images=2, rounds=1)
    entries = image_entries(ie_tower_dataset() / "database")[: args.images]
    schemes = {
        "in turn": (Extractor(ModelConfig(), side_by_side=False), 1),
        "side by side": (Extractor(ModelConfig()), 1),
        f"{args.workers} processes": (Extractor(ModelConfig(), side_by_side=False), args.workers),
    }
    rates: dict[tuple[str, bool], list[float]] = {}
    phases = []
    for round_ in range(args.rounds):
        for busy in (False, True):
            extra = busy_process() if busy else None
            try:
                for name in list(schemes) if round_ % 2 == 0 else list(schemes)[::-1]:
                    load = os.getloadavg()[0]
                    rate = images_per_second(*schemes[name], entries)
                    rates.setdefault((name, busy), []).append(rate)
                    phases.append(
                        {
                            "round": round_,
                            "busy": busy,
                            "scheme": name,
                            "load_average": round(load, 2),
                            "images_per_s": round(rate, 2),
                        }
                    )
                    print(phases[-1], flush=True)
            finally:
                if extra is not None:
                    extra.kill()
    rows, runs = [], {}
    for name in schemes:
        idle, busy = (float(np.median(rates[(name, b)])) for b in (False, True))
        runs[name] = {"idle_images_per_s": round(idle, 2), "busy_images_per_s": round(busy, 2)}
        rows.append([name, round(idle, 2), round(busy, 2)])
    header = ["scheme", "images/s idle (median)", "images/s beside a busy process"]
    table = markdown_table(header, rows) + (
        f"\n\n{len(entries)} IE Tower dev database frames (1280x720), default configuration, {args.rounds} rounds; "
        f"load average (1 min) before each run: {', '.join(str(p['load_average']) for p in phases)}."
    )
    write(
        args.name,
        {
            "images": len(entries),
            "rounds": args.rounds,
            "runs": runs,
            "phases": phases,
            "command": command(),
        },
        table,
    )


if __name__ == "__main__":
    main()
