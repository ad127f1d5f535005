"""ICDAR 2015 dev (images 1-250): detection and end-to-end precision/recall/h-mean at a few detector
resolutions, with time per image, lines against words.

    python benchmarks/icdar2015.py [--det-sides 960,1280,1600] [--direction] [--runtimes onnxruntime]
                                   [--rec-runtimes onnxruntime,openvino] [--name icdar2015]

``--direction`` turns the line crops the direction classifier finds upside down (``rec_direction``);
``--runtimes`` runs the detector on each runtime named (``det_runtime``: onnxruntime, openvino),
``--rec-runtimes`` the recogniser (``rec_runtime``), each with each.
"""

from __future__ import annotations

import argparse
import itertools

from common import DATA, arguments, markdown_table, require, write

from textinplace.config import ModelConfig
from textinplace.evaluation.spot_eval import evaluate_spotter


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--det-sides", default="960,1280,1600")
    parser.add_argument("--direction", action="store_true", help="with the direction classifier")
    parser.add_argument("--runtimes", default=ModelConfig().det_runtime, help="detector runtimes (comma-separated)")
    parser.add_argument("--rec-runtimes", default=ModelConfig().rec_runtime, help="recogniser runtimes")
    parser.add_argument("--name", default="icdar2015")
    args = arguments(parser, det_sides="320")
    root = require(DATA / "icdar2015-dev")
    rows, runs = [], []
    sides = [int(v) for v in args.det_sides.split(",")]
    runtimes = itertools.product(args.runtimes.split(","), args.rec_runtimes.split(","))
    for split_words, (runtime, rec_runtime), det_side in itertools.product((False, True), runtimes, sides):
        model = ModelConfig(
            det_side=det_side,
            split_words=split_words,
            rec_direction=args.direction,
            det_runtime=runtime,
            rec_runtime=rec_runtime,
        )
        result = evaluate_spotter(root, model, progress=False)
        runs.append({"split_words": split_words, "runtime": runtime, "rec_runtime": rec_runtime, **result})
        rows.append(
            ["words" if split_words else "lines", runtime, rec_runtime, det_side]
            + [
                round(100 * result[k], 1)
                for k in ("det_precision", "det_recall", "det_hmean", "e2e_precision", "e2e_recall", "e2e_hmean")
            ]
            + [result["ms_per_image"]]
        )
        print(rows[-1], flush=True)
    header = [
        "boxes",
        "detector runtime",
        "recogniser runtime",
        "det side",
        "det P",
        "det R",
        "det H",
        "e2e P",
        "e2e R",
        "e2e H",
        "ms/img",
    ]
    write(args.name, {"runs": runs}, markdown_table(header, rows))


if __name__ == "__main__":
    main()
