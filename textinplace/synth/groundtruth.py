"""Text ground truth of a rendered view in ICDAR 2015 form: the scene's word quads projected into the image.

A word is kept when it faces the camera, lies in front of it with its centre inside the image, is at
least ``invisible_px`` high, and no wall or box (people, clutter) cuts the line from the camera to its
centre. It is marked ``###`` (do not care) when it is under ``illegible_px`` high, seen more obliquely
than ``oblique_ratio`` allows (projected aspect over true aspect), or cut by the image border (then its
corners are clipped to the image). The thresholds come from :class:`SynthConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from textinplace.synth.building import TextWord
from textinplace.synth.camera import NEAR_M, Camera
from textinplace.synth.config import SynthConfig

DONT_CARE = "###"


@dataclass(frozen=True)
class Box:
    """An axis-aligned box that hides what is behind it: corners ``low`` and ``high`` (x, y, z)."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]


@dataclass(frozen=True)
class ImageText:
    """A word in an image: ``quad`` (4, 2) pixels clockwise from top-left, its text or ``###``, its height."""

    quad: np.ndarray
    text: str
    height_px: float


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _blocked_by_walls(eye: np.ndarray, targets: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Whether each eye->target segment (targets (K, 2)) crosses a wall segment (walls (W, 2, 2)); (K,) bool."""
    if len(walls) == 0 or len(targets) == 0:
        return np.zeros(len(targets), bool)
    ray = targets - eye  # (K, 2)
    start = walls[:, 0]  # (W, 2)
    edge = walls[:, 1] - walls[:, 0]
    denominator = _cross(ray[:, None, :], edge[None, :, :])  # (K, W)
    offset = start[None, :, :] - eye  # (1, W, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(offset, edge[None, :, :]) / denominator
        u = _cross(offset, ray[:, None, :]) / denominator
    hit = (np.abs(denominator) > 1e-12) & (t > 1e-6) & (t < 1 - 1e-4) & (u >= 0) & (u <= 1)
    return hit.any(axis=1)


def _blocked_by_boxes(eye: np.ndarray, targets: np.ndarray, boxes: list[Box]) -> np.ndarray:
    """Whether each eye->target segment (targets (K, 3)) passes through a box; (K,) bool."""
    blocked = np.zeros(len(targets), bool)
    if not boxes or len(targets) == 0:
        return blocked
    ray = targets - eye
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / ray
    for box in boxes:
        t0 = (np.asarray(box.low) - eye) * inverse
        t1 = (np.asarray(box.high) - eye) * inverse
        near = np.nanmax(np.minimum(t0, t1), axis=1)
        far = np.nanmin(np.maximum(t0, t1), axis=1)
        blocked |= (near <= far) & (far > 0) & (near < 1)
    return blocked


def visible_texts(
    camera: Camera,
    words: tuple[TextWord, ...],
    walls: np.ndarray,
    boxes: list[Box],
    config: SynthConfig,
) -> list[ImageText]:
    """The words of the scene that the view from ``camera`` shows; ``walls`` (W, 2, 2) 2D segments."""
    if not words:
        return []
    corners = np.stack([w.corners for w in words])  # (N, 4, 3)
    centres = corners.mean(axis=1)
    normals = np.cross(corners[:, 3] - corners[:, 0], corners[:, 1] - corners[:, 0])
    eye = np.asarray(camera.position, np.float64)
    facing = np.einsum("ij,ij->i", normals, eye - centres) > 0
    pixels, depth = camera.project(corners.reshape(-1, 3))
    pixels, depth = pixels.reshape(-1, 4, 2), depth.reshape(-1, 4)
    centre_px, _ = camera.project(centres)
    inside = (
        (centre_px[:, 0] >= 0)
        & (centre_px[:, 0] < camera.width)
        & (centre_px[:, 1] >= 0)
        & (centre_px[:, 1] < camera.height)
    )
    candidates = np.flatnonzero(facing & (depth > NEAR_M).all(axis=1) & inside)
    seen = ~_blocked_by_walls(eye[:2], centres[candidates, :2], walls)
    seen &= ~_blocked_by_boxes(eye, centres[candidates], boxes)
    texts = []
    for i in candidates[seen]:
        quad = pixels[i]
        height = (np.linalg.norm(quad[3] - quad[0]) + np.linalg.norm(quad[2] - quad[1])) / 2
        width = (np.linalg.norm(quad[1] - quad[0]) + np.linalg.norm(quad[2] - quad[3])) / 2
        if height < config.invisible_px:
            continue
        true_aspect = np.linalg.norm(corners[i, 1] - corners[i, 0]) / np.linalg.norm(corners[i, 3] - corners[i, 0])
        cut = bool(((quad < 0) | (quad > [camera.width - 1, camera.height - 1])).any())
        frontal_enough = width / height >= config.oblique_ratio * true_aspect
        legible = height >= config.illegible_px and frontal_enough and not cut
        clipped = np.clip(quad, 0, [camera.width - 1, camera.height - 1])
        texts.append(ImageText(clipped, words[i].text if legible else DONT_CARE, float(height)))
    return texts


def has_legible_text(texts: list[ImageText], min_height_px: float) -> bool:
    """Whether some legible word is at least ``min_height_px`` high (the default query rule)."""
    return any(t.text != DONT_CARE and t.height_px >= min_height_px for t in texts)


def icdar_lines(texts: list[ImageText]) -> str:
    """ICDAR 2015 ground truth: ``x1,y1,x2,y2,x3,y3,x4,y4,transcription`` per line, integer pixels."""
    lines = []
    for text in texts:
        coordinates = ",".join(str(int(round(v))) for v in text.quad.reshape(-1))
        lines.append(f"{coordinates},{text.text}")
    return "".join(line + "\n" for line in lines)
