"""EfficientNet-Lite0 (the default's M1) in torch against onnxruntime: time per image side by side, and
whether the descriptors, and so the maps built before round 6, answer the same.

    python benchmarks/vpr_runtime.py [--database 1019] [--queries 212] [--name vpr_runtime]

On IE Tower dev (1280x720, resized to the VPR side 640): each image's GeM descriptor through torch's
``extract_features`` and through the exported onnxruntime session, the two taking turns image by
image on one thread. Reports ms per image (median), the largest descriptor difference, and how often
the VPR top-1 and the whole top 100 of a query agree with torch's: for an onnxruntime query against
the torch database (a map built before the change) and for onnxruntime on both sides.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from common import arguments, ie_tower_dataset, markdown_table, write

from textinplace.api import image_entries
from textinplace.backbones.effnet import EffNetBackbone, _export_lite0, _lite0
from textinplace.images import load_image

TOP = 100


def describe_both(backbone: EffNetBackbone, paths: list) -> tuple[np.ndarray, np.ndarray, list[float], list[float]]:
    """(torch descriptors (N, D), onnxruntime descriptors (N, D), torch ms, onnxruntime ms) per image."""
    torch_out, ort_out, torch_ms, ort_ms = [], [], [], []
    for path in paths:
        image = load_image(path)
        start = time.perf_counter()
        x = torch.from_numpy(backbone.network_input(image))
        with torch.inference_mode():
            torch_out.append(backbone.describe([_lite0().extract_features(x)]))
        torch_ms.append(1000 * (time.perf_counter() - start))
        start = time.perf_counter()
        ort_out.append(backbone.describe(backbone.shared(image)))
        ort_ms.append(1000 * (time.perf_counter() - start))
    return np.stack(torch_out), np.stack(ort_out), torch_ms, ort_ms


def top(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """(Q, TOP) database indices by descending inner product (L2-normalised descriptors)."""
    return np.argsort(-(queries @ database.T), axis=1, kind="stable")[:, :TOP]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=int, default=1019)
    parser.add_argument("--queries", type=int, default=212)
    parser.add_argument("--name", default="vpr_runtime")
    args = arguments(parser, database=2, queries=2)
    torch.set_num_threads(1)
    dataset = ie_tower_dataset()
    _lite0()  # the torch model loaded first, so that the next line times the export alone
    start = time.perf_counter()
    _export_lite0()
    export_s = time.perf_counter() - start
    backbone = EffNetBackbone()
    load = [os.getloadavg()[0]]
    db_paths = [e.path for e in image_entries(dataset / "database")][: args.database]
    q_paths = [e.path for e in image_entries(dataset / "queries")][: args.queries]
    db_torch, db_ort, torch_ms, ort_ms = describe_both(backbone, db_paths)
    q_torch, q_ort, q_torch_ms, q_ort_ms = describe_both(backbone, q_paths)
    load.append(os.getloadavg()[0])
    before = top(q_torch, db_torch)
    old_map, new_map = top(q_ort, db_torch), top(q_ort, db_ort)
    runs = {
        "export_s": export_s,
        "torch_ms": float(np.median(torch_ms + q_torch_ms)),
        "onnxruntime_ms": float(np.median(ort_ms + q_ort_ms)),
        "max_abs_diff": float(max(np.abs(db_torch - db_ort).max(), np.abs(q_torch - q_ort).max())),
        "min_cosine": float(min((db_torch * db_ort).sum(1).min(), (q_torch * q_ort).sum(1).min())),
        "queries": len(q_paths),
        "database": len(db_paths),
        "load_average": load,
    }
    rows = []
    for name, ranking in (("onnxruntime query, torch map", old_map), ("onnxruntime query and map", new_map)):
        same_top1 = int((ranking[:, 0] == before[:, 0]).sum())
        same_top = int((ranking == before).all(axis=1).sum())
        runs[name] = {"same_top1": same_top1, "same_top100": same_top}
        rows.append([name, f"{same_top1} of {len(q_paths)}", f"{same_top} of {len(q_paths)}"])
    table = (
        f"EfficientNet-Lite0 + GeM per 1280x720 IE Tower dev image at side 640, one thread, median: torch "
        f"{runs['torch_ms']:.1f} ms, onnxruntime {runs['onnxruntime_ms']:.1f} ms (resize and GeM included); "
        f"largest descriptor difference {runs['max_abs_diff']:.1e}, smallest cosine {runs['min_cosine']:.7f}; "
        f"{len(db_paths)} database and {len(q_paths)} query images; load average {load[0]:.2f} -> {load[1]:.2f}; "
        f"exporting the model to ONNX took {export_s:.2f} s.\n\n"
        + markdown_table(["against torch on both sides", "same VPR top-1", "same top 100"], rows)
    )
    write(args.name, runs, table)


if __name__ == "__main__":
    main()
