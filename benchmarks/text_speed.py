"""Per-query latency and indexing throughput of source trees side by side, idle and beside a busy process.

    python benchmarks/text_speed.py --tree before=/tmp/old --tree now=. [--tree "now 2 threads=.:2"] \
        [--queries 20] [--database 20] [--rounds 2] [--name text_speed]

Each ``--tree NAME=PATH[:THREADS]`` is a copy of the project's ``textinplace`` package (e.g. ``git
archive <commit> textinplace | tar -x -C /tmp/old``), run in its own worker process with the default
configuration (``TEXTINPLACE_THREADS=THREADS`` when given). Each worker indexes the first
``--database`` IE Tower dev frames (1280x720) into a map of its own, then localises the first
``--queries`` query frames; the workers take turns image by image (alternating which goes first), so
every tree sees the same machine load. Each round runs once with the machine as it is and once beside
one extra process that keeps a core busy (``python -c "while True: pass"``). The load average is
recorded at every phase: on a shared machine the absolute figures are upper bounds, the ratios between
trees are what the run measures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import arguments, busy_process, command, ie_tower_dataset, markdown_table, write

WORKER = r"""
import json, sys, time
from pathlib import Path
import textinplace
from textinplace.api import Extractor, Localizer, image_entries, index_images
from textinplace.config import ModelConfig
from textinplace.images import load_image
from textinplace.mapstore import MapStore

map_dir, database = Path(sys.argv[1]), Path(sys.argv[2])
model = ModelConfig()
extractor = Extractor(model)
store = MapStore.create(map_dir, model, extractor.descriptor_dim)
entries = {e.key: e for e in image_entries(database)}
localizer = None
print(json.dumps({"package": str(Path(textinplace.__file__).parent)}), flush=True)
for line in sys.stdin:
    command = json.loads(line)
    if "index" in command:
        start = time.perf_counter()
        index_images(store, extractor, [entries[command["index"]]], progress=False)
        print(json.dumps({"seconds": time.perf_counter() - start}), flush=True)
    else:
        if localizer is None:
            store.close()
            localizer = Localizer(map_dir)
        image = load_image(command["query"])
        start = time.perf_counter()
        result = localizer.localize(image, top=1)
        wall = time.perf_counter() - start
        print(json.dumps({"seconds": wall, "stages": result.seconds, "texts": result.query_texts}), flush=True)
"""


class Worker:
    """One source tree in its own process, answering index and query commands one line at a time."""

    def __init__(self, name: str, tree: Path, threads: str | None, database: Path, scratch: Path):
        env = dict(os.environ, PYTHONPATH=str(tree.resolve()))
        env.pop("TEXTINPLACE_THREADS", None)
        if threads:
            env["TEXTINPLACE_THREADS"] = threads
        self.name = name
        self.process = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(scratch / name.replace(" ", "_")), str(database)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=scratch,  # python -c puts the working folder first on sys.path: never the repository's package
        )
        self.package = self._reply()["package"]
        if Path(self.package) != (tree / "textinplace").resolve():
            raise SystemExit(f"worker {name} imported {self.package}, not the tree {tree}")

    def _reply(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise SystemExit(f"worker {self.name} stopped (see its error above)")
        return json.loads(line)

    def ask(self, command: dict) -> dict:
        self.process.stdin.write(json.dumps(command) + "\n")
        self.process.stdin.flush()
        return self._reply()

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=60)


def median(values: list[float]) -> float:
    ordered = sorted(values)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else (ordered[middle - 1] + ordered[middle]) / 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tree", action="append", help="NAME=PATH[:THREADS] (at least one)")
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--database", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--name", default="text_speed")
    args = arguments(parser, tree=["now=.", "now 2 threads=.:2"], queries=1, database=1, rounds=1)
    if not args.tree:
        parser.error("give at least one --tree NAME=PATH[:THREADS]")
    root = ie_tower_dataset()
    queries = sorted((root / "queries").resolve().iterdir())[: args.queries]  # absolute: workers run elsewhere
    trees = []
    for spec in args.tree:
        name, _, rest = spec.partition("=")
        path, _, threads = rest.partition(":")
        trees.append((name, Path(path), threads or None))
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        database = scratch / "database"
        database.mkdir()
        for path in sorted((root / "database").iterdir())[: args.database]:
            (database / path.name).symlink_to(path.resolve())
        workers = [Worker(name, tree, threads, database, scratch) for name, tree, threads in trees]
        phases: list[dict] = []
        index_s: dict[str, list[float]] = {w.name: [] for w in workers}
        load_before = os.getloadavg()
        for number, entry in enumerate(sorted(p.name for p in database.iterdir())):  # indexing, trees taking turns
            for worker in workers if number % 2 == 0 else workers[::-1]:
                index_s[worker.name].append(worker.ask({"index": entry})["seconds"])
        query_s: dict[tuple[str, bool], list[float]] = {}
        stages: dict[tuple[str, bool], list[dict]] = {}
        texts: dict[str, list] = {}
        for round_ in range(args.rounds):
            for busy in (False, True):
                extra = busy_process() if busy else None
                time.sleep(1.0 if busy else 0.0)
                start_load = os.getloadavg()[0]
                try:
                    for number, query in enumerate(queries):
                        for worker in workers if number % 2 == 0 else workers[::-1]:  # neither always goes first
                            reply = worker.ask({"query": str(query)})
                            query_s.setdefault((worker.name, busy), []).append(reply["seconds"])
                            stages.setdefault((worker.name, busy), []).append(reply["stages"])
                            if round_ == 0 and not busy:
                                texts.setdefault(worker.name, []).append(reply["texts"])
                finally:
                    if extra is not None:
                        extra.kill()
                        extra.wait()
                phases.append({"round": round_, "busy": busy, "load_average": round(start_load, 2)})
                print(phases[-1], flush=True)
        packages = {w.name: w.package for w in workers}
        for worker in workers:
            worker.close()
    rows, runs = [], []
    for name, _, threads in trees:
        idle, busy = median(query_s[(name, False)]), median(query_s[(name, True)])
        stage_ms = {
            stage: round(1000 * median([s.get(stage, 0.0) for s in stages[(name, False)]]), 1)
            for stage in ("extraction", "sts")
        }
        per_image = sum(index_s[name]) / len(index_s[name])
        run = {
            "tree": name,
            "package": packages[name],
            "threads": threads or "default",
            "idle_ms": round(1000 * idle, 1),
            "busy_ms": round(1000 * busy, 1),
            "busy_over_idle": round(busy / idle, 2),
            "idle_stage_ms": stage_ms,
            "index_images_per_s": round(1 / per_image, 2),
            "texts": texts[name],
        }
        runs.append(run)
        rows.append(
            [
                name,
                run["threads"],
                stage_ms["extraction"],
                stage_ms["sts"],
                run["idle_ms"],
                run["busy_ms"],
                run["busy_over_idle"],
                run["index_images_per_s"],
            ]
        )
    reference = runs[0]
    same_texts = {r["tree"]: r["texts"] == reference["texts"] for r in runs[1:]}
    header = [
        "tree",
        "threads",
        "extraction ms",
        "sts ms",
        "query ms (median)",
        "beside a busy process ms",
        "busy / idle",
        "indexing img/s",
    ]
    table = markdown_table(header, rows) + (
        f"\n\nIE Tower dev, 1280x720, default configuration, {len(queries)} queries x {args.rounds} rounds per phase, "
        f"{args.database} database images indexed; trees taking turns image by image. Load average (1 min) before: "
        f"{load_before[0]:.2f}; per phase: {', '.join(str(p['load_average']) for p in phases)}. Query texts equal to "
        f"{reference['tree']}'s: {same_texts}.\n\nCommand: `{command()}`"
    )
    write(args.name, {"command": " ".join(sys.argv), "load_before": load_before, "phases": phases, "runs": runs}, table)


if __name__ == "__main__":
    main()
