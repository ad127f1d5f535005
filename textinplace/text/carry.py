"""Carried text lines: a stream's last read lines followed into its next frame by sparse optical flow.

A door plate seen for ten frames needs reading once or twice, not ten times. A stream keeps a small
grayscale thumbnail of the last frame it read with that frame's lines (:class:`CarriedView`, a few tens
of kB); the next frame it reads is thumbnailed too, each carried line is tracked into it (pyramidal
Lucas-Kanade on a grid of points over the line, checked forwards and backwards) and moved, and the
spotter takes a carried line's words for the detected line it covers instead of reading it again
(:meth:`~textinplace.text.spotter.TextSpotter.read_lines`). When the whole view has not moved (a robot
waiting at a door or a lift), even the detector is skipped: :func:`follow` says the frame is still.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from textinplace.images import resize_long_side
from textinplace.text.spotter import ReadLine

THUMB_SIDE = 256  # the thumbnail's longer side (pixels): 36.9 kB for a 16:9 frame
LINE_GRID = 3  # points per side of the grid tracked over each line
VIEW_GRID = (8, 6)  # points across and down tracked over the whole view
FORWARD_BACKWARD_PX = 1.0  # a point is tracked when it comes back within this (thumbnail pixels)
STILL_PX = 0.5  # the view is still when 90 % of its points moved less than this (thumbnail pixels) ...
STILL_SHARE = 0.9  # ... and at least this share of them was tracked
_LK = {"winSize": (15, 15), "maxLevel": 3, "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)}


@dataclass(frozen=True)
class CarriedView:
    """A stream's last read frame: its (h, w) uint8 grayscale thumbnail, thumbnail pixels per frame pixel,
    and the lines read in it (frame pixels)."""

    gray: np.ndarray
    scale: float
    lines: tuple[ReadLine, ...]

    @property
    def nbytes(self) -> int:
        return self.gray.nbytes + sum(
            64 + 16 * len(line.words) + sum(len(w.text) for w in line.words) for line in self.lines
        )


def thumbnail(image: np.ndarray) -> tuple[np.ndarray, float]:
    """RGB uint8 (H, W, 3) -> ((h, w) uint8 gray at :data:`THUMB_SIDE` on the longer side, h / H)."""
    small = resize_long_side(image, THUMB_SIDE)
    return cv2.cvtColor(np.ascontiguousarray(small), cv2.COLOR_RGB2GRAY), small.shape[0] / image.shape[0]


def track(previous: np.ndarray, current: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) thumbnail points of ``previous`` -> (their (N, 2) places in ``current``, (N,) tracked or not):
    pyramidal Lucas-Kanade, kept where tracking back lands within :data:`FORWARD_BACKWARD_PX`."""
    if previous.shape != current.shape:
        return points, np.zeros(len(points), bool)
    start = points.astype(np.float32).reshape(-1, 1, 2)
    moved, ok, _ = cv2.calcOpticalFlowPyrLK(previous, current, start, None, **_LK)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(current, previous, moved, None, **_LK)
    error = np.linalg.norm((back - start).reshape(-1, 2), axis=1)
    tracked = ok.ravel().astype(bool) & ok_back.ravel().astype(bool) & (error < FORWARD_BACKWARD_PX)
    return moved.reshape(-1, 2), tracked


def _grid(x0: float, y0: float, x1: float, y1: float, across: int, down: int) -> np.ndarray:
    """(across * down, 2) points evenly inside the box (x0, y0) - (x1, y1)."""
    xs = x0 + (np.arange(across) + 0.5) * (x1 - x0) / across
    ys = y0 + (np.arange(down) + 0.5) * (y1 - y0) / down
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def follow(view: CarriedView, gray: np.ndarray) -> tuple[list[ReadLine], bool]:
    """``view``'s lines moved into the frame whose :func:`thumbnail` is ``gray`` (the lines that could
    not be tracked, or left the frame, are dropped), and whether the frame shows the view unmoved.

    Each line moves with the median motion of the tracked points of a grid over it (at least 3 of 9),
    and scales with their spread about it."""
    height, width = gray.shape
    quads = [np.asarray(line.quad, np.float32) * view.scale for line in view.lines]
    grids = [_grid(0, 0, width, height, *VIEW_GRID)] + [_line_grid(quad) for quad in quads]
    moved, tracked = track(view.gray, gray, np.concatenate(grids))  # one pyramid pair for every point
    ends = np.cumsum([len(g) for g in grids])[:-1]
    moved, tracked = np.split(moved, ends), np.split(tracked, ends)
    shift = np.linalg.norm(moved[0] - grids[0], axis=1)[tracked[0]]
    still = tracked[0].mean() >= STILL_SHARE and float(np.percentile(shift, 90)) < STILL_PX
    lines = []
    for line, quad, points, after, ok in zip(view.lines, quads, grids[1:], moved[1:], tracked[1:]):
        if ok.sum() < 3:
            continue
        before, after = points[ok], after[ok]
        centre, new_centre = np.median(before, axis=0), np.median(after, axis=0)
        spread = np.median(np.linalg.norm(before - centre, axis=1))
        scale = np.median(np.linalg.norm(after - new_centre, axis=1)) / spread if spread > 0 else 1.0
        placed = (new_centre + scale * (quad - centre)) / view.scale
        inside = (placed >= 0).all() and (placed[:, 0] <= width / view.scale).all()
        if inside and (placed[:, 1] <= height / view.scale).all():
            lines.append(line.moved(placed.astype(np.float32)))
    return lines, bool(still)


def _line_grid(quad: np.ndarray) -> np.ndarray:
    """(LINE_GRID ** 2, 2) thumbnail points over a line's (4, 2) thumbnail quad, padded to a few pixels of
    texture around a tiny plate."""
    (x0, y0), (x1, y1) = quad.min(axis=0), quad.max(axis=0)
    pad = max(0.0, 4.0 - min(x1 - x0, y1 - y0) / 2)
    return _grid(x0 - pad, y0 - pad, x1 + pad, y1 + pad, LINE_GRID, LINE_GRID)
