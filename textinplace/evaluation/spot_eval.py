"""Run the text-spotting branch over an ICDAR 2015-style folder and score it."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from textinplace.config import ModelConfig
from textinplace.evaluation.spotting import evaluate_spotting, load_icdar_folder, read_icdar_gt
from textinplace.images import load_image
from textinplace.text.spotter import PPOCRDetector, TextSpotter


def evaluate_spotter(root: str | Path, model: ModelConfig | None = None, progress: bool = True) -> dict:
    """Detection and end-to-end precision / recall / h-mean at IoU >= 0.5, and seconds per image.

    ``root`` holds ``images/img_N.jpg`` and ``gts/gt_img_N.txt``; the detector's resolution and
    thresholds and the recogniser's minimum confidence come from ``model``.
    """
    model = model or ModelConfig()
    detector = PPOCRDetector.for_model(model)
    spotter = TextSpotter.from_config(model, detector)
    pairs = load_icdar_folder(root)
    predictions, truths, seconds = [], [], []
    for image_path, gt_path in tqdm(pairs, desc="spotting", unit="img", disable=not progress):
        image = load_image(image_path)
        start = time.perf_counter()
        boxes = spotter.spot(image)
        seconds.append(time.perf_counter() - start)
        predictions.append([(np.asarray(b.quad, np.float32), b.text) for b in boxes])
        truths.append(read_icdar_gt(gt_path))
    result = evaluate_spotting(predictions, truths)
    result.update(
        det_side=model.det_side,
        text_branch=model.text_branch,
        ms_per_image=round(1000.0 * float(np.mean(seconds)), 1) if seconds else 0.0,
        root=str(root),
    )
    return result
