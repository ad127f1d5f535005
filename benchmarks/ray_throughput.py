"""Indexing throughput: one process of 2 threads against Ray (2 actors of 1 thread), same images.

    TEXTINPLACE_WORK=/work/runs/benchmarks python benchmarks/ray_throughput.py --images 100 [--rounds 1]

The images are the first N IE Tower dev database images (WORK/ie-tower/database, linked into
WORK/ray-throughput/images); each round builds both maps from scratch, alternating, and times the whole
call (model loading and the Ray runtime's start included).
"""

from __future__ import annotations

import argparse
import os
import shutil
import time

from common import WORK, arguments, ie_tower_dataset, markdown_table, write

from textinplace.api import build_map
from textinplace.config import ModelConfig
from textinplace.distributed import build_map_on_ray


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=1)
    args = arguments(parser, images=2)
    source = sorted((ie_tower_dataset() / "database").glob("*.jpg"))[: args.images]
    root = WORK / "ray-throughput"
    images = root / "images"
    shutil.rmtree(images, ignore_errors=True)
    images.mkdir(parents=True)
    for path in source:
        (images / path.name).symlink_to(path.resolve())
    runs = []
    for round_ in range(args.rounds):
        for mode in ("single", "ray"):
            map_dir = root / f"map-{mode}"
            shutil.rmtree(map_dir, ignore_errors=True)
            load = os.getloadavg()
            tick = time.perf_counter()
            if mode == "single":
                os.environ["TEXTINPLACE_THREADS"] = "2"
                store = build_map(images, map_dir, ModelConfig(), progress=False)
            else:
                os.environ["TEXTINPLACE_THREADS"] = "1"
                store = build_map_on_ray(images, map_dir, ModelConfig(), workers=2, progress=False)
            seconds = time.perf_counter() - tick
            runs.append(
                {
                    "round": round_,
                    "mode": mode,
                    "images": len(store),
                    "seconds": round(seconds, 1),
                    "images_per_s": round(len(store) / seconds, 3),
                    "load_before": load,
                }
            )
            print(runs[-1], flush=True)
    rows = [
        [
            r["round"],
            r["mode"],
            r["images"],
            r["seconds"],
            r["images_per_s"],
            " ".join(f"{v:.1f}" for v in r["load_before"]),
        ]
        for r in runs
    ]
    header = ["round", "mode", "images", "seconds", "images/s", "load 1/5/15 min before"]
    write("ray_throughput", {"runs": runs}, markdown_table(header, rows))


if __name__ == "__main__":
    main()
