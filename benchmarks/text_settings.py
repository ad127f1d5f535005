"""Detector settings on ICDAR 2015 dev (images 1-250), one change at a time, kept when it pays.

    python benchmarks/text_settings.py [--images 250] [--name text_settings]

Starting from the reading settings of ``ModelConfig`` before issue 12 (side 960, rapidocr's
normalisation and DB settings, dilation, words kept with their punctuation), each row tries one change
on top of the changes kept so far and keeps it when the end-to-end h-mean rises (greedy forward
selection). Rows that differ only in the DB post-processing share one probability map per image. The
last row turns the line crops rapidocr's direction classifier finds upside down (``rec_direction``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace

import numpy as np
from common import DATA, arguments, command, markdown_table, require, write

from textinplace.config import ModelConfig
from textinplace.evaluation.spotting import evaluate_spotting, load_icdar_folder, read_icdar_gt
from textinplace.images import load_image
from textinplace.text.spotter import PPOCRDetector, TextSpotter

BEFORE = ModelConfig(
    det_side=960,
    det_thresh=0.3,
    det_box_thresh=0.5,
    det_unclip_ratio=1.6,
    det_dilation=True,
    det_normalisation="half",
    trim_punctuation=False,
)
CHANGES = [
    ("before issue 12", {}),
    ("no dilation", {"det_dilation": False}),
    ("trim punctuation", {"trim_punctuation": True}),
    ("thresh 0.2", {"det_thresh": 0.2}),
    ("box_thresh 0.45", {"det_box_thresh": 0.45}),
    ("unclip 1.4", {"det_unclip_ratio": 1.4}),
    ("ImageNet mean/std", {"det_normalisation": "imagenet"}),
    ("side 1280", {"det_side": 1280}),
    ("direction classifier", {"rec_direction": True}),
]
METRICS = ("det_precision", "det_recall", "det_hmean", "e2e_precision", "e2e_recall", "e2e_hmean")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=250)
    parser.add_argument("--name", default="text_settings")
    args = arguments(parser, images=1)
    pairs = load_icdar_folder(require(DATA / "icdar2015-dev"))[: args.images]
    images = [load_image(image_path) for image_path, _ in pairs]
    truths = [read_icdar_gt(gt_path) for _, gt_path in pairs]
    maps: dict[tuple, tuple[list[np.ndarray], list[float]]] = {}
    rows, runs = [], []
    kept, best = BEFORE, -1.0
    for name, change in CHANGES:
        model = replace(kept, **change)
        detector = PPOCRDetector.for_model(model)
        spotter = TextSpotter.from_config(model, detector)
        key = (model.det_side, model.det_normalisation)
        if key not in maps:  # the probability maps of this side and normalisation, timed
            probabilities, seconds = [], []
            for image in images:
                start = time.perf_counter()
                probabilities.append(detector.whole_probability(detector.prepare(image)))
                seconds.append(time.perf_counter() - start)
            maps[key] = (probabilities, seconds)
        probabilities, map_seconds = maps[key]
        predictions, seconds = [], []
        load = os.getloadavg()[0]
        for image, probability in zip(images, probabilities):
            start = time.perf_counter()
            boxes = spotter.spot(image, probability)
            seconds.append(time.perf_counter() - start)
            predictions.append([(np.asarray(b.quad, np.float32), b.text) for b in boxes])
        result = evaluate_spotting(predictions, truths)
        ms = round(1000 * (float(np.mean(map_seconds)) + float(np.mean(seconds))), 1)
        keep = result["e2e_hmean"] > best
        if keep:
            kept, best = model, result["e2e_hmean"]
        run = {"change": name, "kept": keep, "model": model.text_settings(), "ms_per_image": ms}
        run.update({k: result[k] for k in METRICS}, load_average=round(load, 2))
        runs.append(run)
        scores = [round(100 * result[k], 1) for k in METRICS]
        rows.append([name, "yes" if keep else "no", *scores, ms, run["load_average"]])
        print(rows[-1], flush=True)
    header = ["change (on the kept ones)", "kept", "det P", "det R", "det H", "e2e P", "e2e R", "e2e H", "ms/img"]
    header.append("load avg")
    table = markdown_table(header, rows) + (
        f"\n\nICDAR 2015 dev images 1-{len(images)}, words (split at the recogniser's CTC positions), IoU >= 0.5, "
        f"no lexicon; one thread. Kept: {kept.text_settings()}.\n\n"
        f"Command: `{command()}`"
    )
    write(args.name, {"command": " ".join(sys.argv), "runs": runs}, table)


if __name__ == "__main__":
    main()
