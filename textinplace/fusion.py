"""Floor belief and answer confidence from retrieval and text evidence (pure functions over arrays).

A frame's evidence about the floor it was taken on comes from two places: the similarity mass of its
VPR top-K on each floor, and the map-learned floor evidence of its texts (:mod:`textinplace.text.floors`).
A discrete Bayes filter over the map's floors carries that belief from frame to frame
(:mod:`textinplace.stream`); one frame alone uses the same functions from a uniform prior.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def similarity_weights(distances: np.ndarray, temperature: float) -> np.ndarray:
    """(K,) squared L2 distances between unit descriptors -> (K,) softmax weights of their cosines.

    Raises:
        ValueError: a temperature that is not positive.
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    if len(distances) == 0:
        return np.zeros(0)
    cosine = 1.0 - np.asarray(distances, dtype=np.float64) / 2.0
    logits = (cosine - cosine.max()) / temperature
    weights = np.exp(logits)
    return weights / weights.sum()


def floor_mass(candidate_floors: np.ndarray, weights: np.ndarray, floors: Sequence[int]) -> np.ndarray:
    """(F,) share of the (K,) ``weights`` that lies on each of ``floors`` (sums to 1 when K > 0)."""
    candidate_floors = np.asarray(candidate_floors)
    return np.array([weights[candidate_floors == f].sum() for f in floors], dtype=np.float64)


def observation_likelihood(
    mass: np.ndarray, votes: Mapping[int, float], floors: Sequence[int], least: float, text_strength: float
) -> np.ndarray:
    """(F,) likelihood of one frame on each floor: VPR ``mass`` (F,) lifted to at least ``least``,
    times ``exp(text_strength * vote)`` for the floors its texts point to (``votes`` sums to 1 or 0)."""
    vpr = least + (1.0 - least) * mass / max(float(mass.max(initial=0.0)), 1e-12)
    text = np.exp(text_strength * np.array([votes.get(f, 0.0) for f in floors]))
    return vpr * text


def predict(belief: np.ndarray, seconds: float, change_per_s: float, forget_after_s: float = 0.0) -> np.ndarray:
    """(F,) belief after ``seconds``: each floor keeps ``exp(-change_per_s * seconds)`` of its mass and
    spreads the rest evenly over the other floors; after more than ``forget_after_s`` (0: never) the
    belief is even: the camera may have ridden to any floor meanwhile."""
    count = len(belief)
    if count < 2 or seconds <= 0:
        return belief.copy()
    if 0 < forget_after_s < seconds:
        return np.full(count, 1.0 / count)
    stay = float(np.exp(-change_per_s * seconds))
    return stay * belief + (1.0 - stay) * (1.0 - belief) / (count - 1)


def climb(belief: np.ndarray, names: Sequence[tuple], storeys: float, spread: float) -> np.ndarray:
    """(F,) belief after the camera climbed ``storeys`` storeys (its height change over the storey height;
    negative: down) with an error of ``spread`` storeys: the mass of floor ``i`` (``names[i]``: (building,
    floor number)) moves to the floors ``j`` of its building in proportion to
    ``exp(-(n_j - n_i - storeys)^2 / (2 spread^2))``, so a climb past the map's floors ends on the nearest.

    Raises:
        ValueError: a ``spread`` that is not positive.
    """
    if spread <= 0:
        raise ValueError(f"spread must be positive, got {spread}")
    buildings = [building for building, _ in names]
    numbers = np.array([number for _, number in names], dtype=np.float64)
    offset = numbers[None, :] - numbers[:, None] - storeys  # (F, F): from floor i (rows) to floor j
    same = np.array([[a == b for b in buildings] for a in buildings], dtype=bool).reshape(len(names), len(names))
    logits = np.where(same, -0.5 * (offset / spread) ** 2, -np.inf)
    moves = np.exp(logits - logits.max(axis=1, keepdims=True))
    return belief @ (moves / moves.sum(axis=1, keepdims=True))


def update(prior: np.ndarray, likelihood: np.ndarray) -> np.ndarray:
    """(F,) posterior, normalised; a vanishing product falls back to the likelihood alone."""
    posterior = prior * likelihood
    total = posterior.sum()
    if total <= 1e-300:
        posterior, total = likelihood.astype(np.float64), likelihood.sum()
    return posterior / total


def place_agreement(
    xy: np.ndarray, candidate_floors: np.ndarray, weights: np.ndarray, top: int, radius_m: float
) -> float:
    """Share of the top-K ``weights`` (K,) on the floor of candidate ``top`` that lies within ``radius_m``
    of it (``xy`` (K, 2) metres): 1 when every similar image there agrees on the place."""
    same_floor = candidate_floors == candidate_floors[top]
    near = same_floor & (np.hypot(*(xy - xy[top]).T) <= radius_m)
    on_floor = weights[same_floor].sum()
    return float(weights[near].sum() / on_floor) if on_floor > 0 else 0.0
