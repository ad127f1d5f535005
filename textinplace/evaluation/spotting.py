"""ICDAR 2015 (Robust Reading, challenge 4) text detection and end-to-end metrics, as pure functions.

The protocol follows the RRC scripts (tasks 4.1 and 4.4, "generic", no lexicon):

* polygon IoU (shapely; self-intersecting quadrilaterals are made valid first);
* a detection that covers a don't-care (``###``) box, IoU >= the threshold or more than half of its own area
  inside it, is dropped from both counts before matching; don't-care boxes never count in recall;
* remaining pairs with IoU >= the threshold are matched one-to-one, greedily by decreasing IoU (the RRC
  scripts take pairs in file order and need IoU > 0.5; the two differ only on ties and crowded boxes);
* end-to-end: a geometric match counts only when the transcriptions agree, case-insensitively, where the
  ground truth may also lose one leading and/or one trailing character of ``!?.:,*"()·[]/'`` (the RRC rule:
  ground truth "B1," accepts "b1", but a predicted "exit." does not match ground truth "EXIT").

Precision, recall and hmean are computed from counts summed over all images (0 when a count is 0).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from textinplace.datasets.layout import IMAGE_SUFFIXES, LayoutError
from textinplace.text.normalize import EDGE_PUNCTUATION

DONT_CARE = "###"
DONT_CARE_COVER = 0.5

Prediction = tuple[np.ndarray, str]


@dataclass(frozen=True, eq=False)
class GtBox:
    """A ground-truth quadrilateral, (4, 2) pixel corners, and its transcription (``###``: don't care)."""

    quad: np.ndarray
    text: str

    @property
    def dont_care(self) -> bool:
        return self.text == DONT_CARE


def read_icdar_gt(path: str | Path) -> list[GtBox]:
    """Read ``x1,y1,...,x4,y4,transcription`` lines (UTF-8, optional BOM; commas allowed in the transcription).

    Raises:
        ValueError: a line without 8 numbers and a transcription; the message names the file and line.
    """
    boxes = []
    for number, line in enumerate(Path(path).read_text(encoding="utf-8-sig").splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split(",", 8)
        try:
            if len(fields) < 9:
                raise ValueError("too few fields")
            quad = np.array([float(v) for v in fields[:8]]).reshape(4, 2)
        except ValueError as error:
            raise ValueError(f"{path} line {number}: expected 'x1,y1,...,x4,y4,transcription' ({error})") from None
        boxes.append(GtBox(quad, fields[8]))
    return boxes


def load_icdar_folder(root: str | Path) -> list[tuple[Path, Path]]:
    """The (image, ground truth) pairs of ``root/images/img_N.*`` and ``root/gts/gt_img_N.txt``, sorted by N.

    Raises:
        LayoutError: a missing folder, no image, or images without a ground-truth file.
    """
    root = Path(root)
    images_dir, gts_dir = root / "images", root / "gts"
    for folder in (images_dir, gts_dir):
        if not folder.is_dir():
            raise LayoutError(f"{folder}: no such folder; an ICDAR folder holds images/img_N.jpg and gts/gt_img_N.txt")
    pattern = re.compile(r"^img_(\d+)$")
    images = sorted(
        (int(m.group(1)), p)
        for p in images_dir.iterdir()
        if p.suffix.lower() in IMAGE_SUFFIXES and (m := pattern.match(p.stem))
    )
    if not images:
        raise LayoutError(f"{images_dir}: no images named img_N.jpg")
    pairs = [(image, gts_dir / f"gt_{image.stem}.txt") for _, image in images]
    missing = [gt.name for _, gt in pairs if not gt.is_file()]
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise LayoutError(f"{gts_dir}: {len(missing)} ground-truth file(s) missing: {shown}")
    return pairs


def _polygons(quads: list[np.ndarray]) -> np.ndarray:
    if not quads:
        return np.empty(0, dtype=object)
    return shapely.make_valid(shapely.polygons(np.asarray(quads, dtype=float).reshape(-1, 4, 2)))


def overlaps(det_quads: list[np.ndarray], gt_quads: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(IoU, intersection / detection area), both (num_det, num_gt); 0 where an area is 0."""
    dets, gts = _polygons(det_quads), _polygons(gt_quads)
    inter = shapely.area(shapely.intersection(dets[:, None], gts[None, :])).reshape(len(dets), len(gts))
    det_area = shapely.area(dets)[:, None]
    union = det_area + shapely.area(gts)[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
        cover = np.where(det_area > 0, inter / det_area, 0.0)
    return iou, cover


def match_greedy(iou: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """One-to-one (row, column) pairs with IoU >= threshold, taken by decreasing IoU (ties in index order)."""
    rows, cols = np.nonzero(iou >= threshold)
    order = np.argsort(-iou[rows, cols], kind="stable")
    used_rows, used_cols, pairs = set(), set(), []
    for r, c in zip(rows[order].tolist(), cols[order].tolist()):
        if r not in used_rows and c not in used_cols:
            used_rows.add(r)
            used_cols.add(c)
            pairs.append((r, c))
    return pairs


def transcription_match(gt: str, det: str) -> bool:
    """Case-insensitive equality; the ground truth may drop one edge punctuation mark at either end."""
    gt, det = gt.upper(), det.upper()
    head = 1 if gt[:1] and gt[0] in EDGE_PUNCTUATION else 0
    tail = 1 if len(gt) > head and gt[-1] in EDGE_PUNCTUATION else 0
    return det in {gt, gt[head:], gt[: len(gt) - tail], gt[head : len(gt) - tail]}


def spotting_counts(predictions: list[Prediction], ground_truth: list[GtBox], iou_threshold: float = 0.5) -> dict:
    """Counts for one image: ``num_gt`` and ``num_det`` (don't cares left out), ``det_tp``, ``e2e_tp``."""
    det_quads = [np.asarray(quad, dtype=float) for quad, _ in predictions]
    iou, cover = overlaps(det_quads, [box.quad for box in ground_truth])
    care = np.array([not box.dont_care for box in ground_truth], dtype=bool)
    covers_dont_care = ((iou >= iou_threshold) | (cover > DONT_CARE_COVER))[:, ~care].any(axis=1)
    det_keep, gt_keep = np.flatnonzero(~covers_dont_care), np.flatnonzero(care)
    pairs = match_greedy(iou[np.ix_(det_keep, gt_keep)], iou_threshold)
    e2e = sum(transcription_match(ground_truth[gt_keep[g]].text, predictions[det_keep[d]][1]) for d, g in pairs)
    return {"num_gt": len(gt_keep), "num_det": len(det_keep), "det_tp": len(pairs), "e2e_tp": int(e2e)}


def spotting_scores(tp: int, num_gt: int, num_det: int) -> tuple[float, float, float]:
    """(precision, recall, hmean) from summed counts; 0 where the denominator is 0."""
    precision = tp / num_det if num_det else 0.0
    recall = tp / num_gt if num_gt else 0.0
    hmean = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return precision, recall, hmean


def evaluate_spotting(
    predictions: list[list[Prediction]], ground_truths: list[list[GtBox]], iou_threshold: float = 0.5
) -> dict:
    """Detection and end-to-end precision/recall/hmean over images, with the summed counts.

    ``predictions[i]`` holds (quad (4, 2), text) for image i, ``ground_truths[i]`` its boxes.

    Returns:
        ``{"num_images", "num_gt", "num_det", "det_tp", "e2e_tp", "det_precision", "det_recall", "det_hmean",
        "e2e_precision", "e2e_recall", "e2e_hmean"}``.
    """
    if len(predictions) != len(ground_truths):
        raise ValueError(f"{len(predictions)} prediction lists for {len(ground_truths)} ground truths")
    totals = {"num_gt": 0, "num_det": 0, "det_tp": 0, "e2e_tp": 0}
    for image_predictions, ground_truth in zip(predictions, ground_truths):
        for key, value in spotting_counts(image_predictions, ground_truth, iou_threshold).items():
            totals[key] += value
    result: dict = {"num_images": len(ground_truths), **totals}
    for prefix in ("det", "e2e"):
        scores = spotting_scores(totals[f"{prefix}_tp"], totals["num_gt"], totals["num_det"])
        result.update(zip((f"{prefix}_precision", f"{prefix}_recall", f"{prefix}_hmean"), scores))
    return result
