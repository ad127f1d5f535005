"""Photometric and geometric augmentation of a training image, for the cached augmented copies.

M1 is frozen, so augmenting means caching M1's features of a few altered copies of each image: a random
crop of 70-100 % of each side (same aspect ratio, resized back, so the feature map keeps its shape) and a
colour jitter of brightness, contrast and saturation. No flips: mirrored text and layouts are other places.
"""

from __future__ import annotations

import cv2
import numpy as np

CROP_SCALE = (0.7, 1.0)
JITTER = 0.3
VERSION = "crop0.7-1.0/jitter0.3/v1"  # part of the cache key: change it with the parameters above


def augment(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An augmented copy of an RGB uint8 (H, W, 3) image, of the same shape."""
    height, width = image.shape[:2]
    scale = rng.uniform(*CROP_SCALE)
    crop_w, crop_h = max(1, round(width * scale)), max(1, round(height * scale))
    x0 = int(rng.integers(0, width - crop_w + 1))
    y0 = int(rng.integers(0, height - crop_h + 1))
    crop = image[y0 : y0 + crop_h, x0 : x0 + crop_w]
    out = cv2.resize(crop, (width, height), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    brightness, contrast, saturation = rng.uniform(1 - JITTER, 1 + JITTER, 3)
    out *= brightness
    out = (out - out.mean()) * contrast + out.mean()
    gray = out.mean(axis=2, keepdims=True)
    out = gray + (out - gray) * saturation
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
