"""Batches of P places x K images (GSV-Cities style), over cached copies of each image."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Batch:
    """``images`` (B,) sample indices, ``copies`` (B,) which cached copy of each, ``labels`` (B,) class ids."""

    images: np.ndarray
    copies: np.ndarray
    labels: np.ndarray


def iterations_per_epoch(num_classes: int, places: int) -> int:
    """One pass over the classes: ceil(classes / P)."""
    return max(1, math.ceil(num_classes / places))


def epoch_batches(
    labels: np.ndarray, places: int, per_place: int, copies: int, iterations: int, rng: np.random.Generator
) -> list[Batch]:
    """``iterations`` batches; classes are drawn in shuffled passes, each class at most once per batch.

    Each class contributes ``per_place`` distinct images when it has that many (with repeats otherwise),
    each with a random copy in ``0 .. copies - 1``. A batch holds ``min(places, classes)`` classes.
    """
    if places < 2 or per_place < 2:
        raise ValueError(f"a batch needs at least 2 places of 2 images, got {places} x {per_place}")
    members = [np.flatnonzero(labels == c) for c in range(int(labels.max()) + 1)]
    classes = np.array([c for c, m in enumerate(members) if len(m)])
    if len(classes) < 2:
        raise ValueError("training needs at least 2 classes")
    places = min(places, len(classes))
    order: list[int] = []
    batches = []
    for _ in range(iterations):
        while len(order) < places:
            tail = set(order)
            order += [int(c) for c in rng.permutation(classes) if int(c) not in tail]
        chosen, order = order[:places], order[places:]
        images = np.concatenate(
            [rng.choice(members[c], per_place, replace=len(members[c]) < per_place) for c in chosen]
        )
        batches.append(Batch(images, rng.integers(0, copies, len(images)), labels[images]))
    return batches
