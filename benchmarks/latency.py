"""Latency per query and stage, shared backbone (ppocr) against separate models (effnet), side by side
(like the paper's Table V), plus indexing throughput and map size per image.

    python benchmarks/latency.py [--images N] [--det-sides 640,960] [--runtimes onnxruntime,openvino]

Runs on the first N query images of the demo building (640x480; rendered if absent) and of IE Tower
dev (1280x720, if present). Each configuration sees the same images in the same process, after one
warm-up image; the load average is recorded, since other work on the machine inflates every figure.
``--runtimes``: the detector's (``ModelConfig.det_runtime``), each configuration with each.
"""

from __future__ import annotations

import argparse
import itertools
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from common import DATA, SMOKE_BUILDING, WORK, arguments, ie_tower_dataset, markdown_table, write

from textinplace.api import Extractor, Localizer, image_entries, index_images
from textinplace.config import RUNTIMES, ModelConfig, RerankConfig
from textinplace.demo import ensure_building
from textinplace.images import load_image
from textinplace.mapstore import MapStore


def time_queries(backbone: str, det_side: int, runtime: str, database: Path, queries: list[Path]) -> dict:
    """Index ``database`` (timed), then localise each query: mean ms per stage."""
    model = ModelConfig(backbone=backbone, det_side=det_side, det_runtime=runtime)
    extractor = Extractor(model)
    with tempfile.TemporaryDirectory() as folder:
        store = MapStore.create(Path(folder) / "map", model, extractor.descriptor_dim)
        entries = image_entries(database)
        extractor(load_image(entries[0].path))  # warm-up
        start = time.perf_counter()
        index_images(store, extractor, entries, progress=False)
        indexing_s = time.perf_counter() - start
        store.close()
        size = sum(f.stat().st_size for f in (Path(folder) / "map").iterdir())
        localizer = Localizer(Path(folder) / "map", RerankConfig())
        seconds, walls = [], []
        for query in queries:
            image = load_image(query)
            start = time.perf_counter()
            seconds.append(localizer.localize(image, top=1).seconds)
            walls.append(time.perf_counter() - start)
    stages = {
        stage: round(1000 * float(np.mean([s[stage] for s in seconds])), 1)
        for stage in ("extraction", "retrieval", "sts", "rerank")
    }
    return {
        "ms": stages,
        "total_ms": round(1000 * float(np.mean(walls)), 1),  # the call's wall time: the branches run side by side
        "index_images_per_s": round(len(entries) / indexing_s, 2),
        "map_bytes_per_image": int(size / len(entries)),
        "database_images": len(entries),
        "descriptor_dim": extractor.descriptor_dim,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--det-sides", default="640,960")
    parser.add_argument("--runtimes", default=",".join(RUNTIMES), help="the detector's runtimes")
    parser.add_argument(
        "--building", type=Path, default=WORK.parent / "demo" / "building-demo-0", help="rendered when absent"
    )
    args = arguments(parser, images=2, det_sides="320", building=SMOKE_BUILDING)
    sets = {}
    demo = ensure_building(args.building, "demo", 0)
    sets["demo building 640x480"] = demo
    if (WORK / "ie-tower" / "queries").is_dir() or (DATA / "ie-tower-dev").is_dir():
        sets["IE Tower 1280x720"] = ie_tower_dataset()
    rows, runs = [], []
    for name, root in sets.items():
        queries = sorted((root / "queries").iterdir())[: args.images]
        with tempfile.TemporaryDirectory() as folder:
            database = Path(folder) / "database"
            database.mkdir()
            for path in sorted((root / "database").iterdir())[: args.images]:
                (database / path.name).symlink_to(path.resolve())
            sides = [int(v) for v in args.det_sides.split(",")]
            for det_side, runtime, backbone in itertools.product(sides, args.runtimes.split(","), ("ppocr", "effnet")):
                load = os.getloadavg()[0]
                run = time_queries(backbone, det_side, runtime, database, queries)
                run.update(images=name, backbone=backbone, det_side=det_side, runtime=runtime)
                run.update(load_average=round(load, 2))
                runs.append(run)
                ms = run["ms"]
                rows.append(
                    [
                        name,
                        backbone,
                        runtime,
                        det_side,
                        ms["extraction"],
                        ms["retrieval"],
                        ms["sts"],
                        ms["rerank"],
                        run["total_ms"],
                        run["index_images_per_s"],
                        run["map_bytes_per_image"],
                        run["load_average"],
                    ]
                )
                print(rows[-1], flush=True)
    header = [
        "images",
        "backbone",
        "detector runtime",
        "det side",
        "extraction ms",
        "retrieval ms",
        "sts ms",
        "rerank ms",
        "total ms",
        "indexing img/s",
        "map bytes/img",
        "load avg",
    ]
    write("latency", {"runs": runs}, markdown_table(header, rows))


if __name__ == "__main__":
    main()
