"""Re-ranking the VPR top-K by text similarity (pure functions over arrays and lists)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from textinplace.text.scores import Score


@dataclass(frozen=True)
class Reranked:
    """The re-ranked candidates.

    Attributes:
        order: (K,) positions into the VPR candidate list, best first.
        scores: (K,) text scores in the new order.
        matched: for each candidate in the new order, the query texts it shares.
    """

    order: np.ndarray
    scores: np.ndarray
    matched: list[list[str]]


def rerank(
    query_texts: Sequence[str],
    candidate_texts: Sequence[Sequence[str]],
    score: Score,
    bonus: np.ndarray | None = None,
) -> Reranked:
    """Sort candidates by text score, highest first; a stable sort, so ties keep the VPR order.

    Args:
        query_texts: the query's filtered, normalised texts. Empty: the VPR order is kept.
        candidate_texts: each VPR candidate's filtered texts, in VPR order.
        score: a function from :mod:`textinplace.text.scores`.
        bonus: (K,) added to the text scores (e.g. the map-learned floor evidence), or None.
    """
    count = len(candidate_texts)
    if not query_texts:
        return Reranked(np.arange(count), np.zeros(count), [[] for _ in range(count)])
    results = [score(query_texts, texts) for texts in candidate_texts]
    scores = np.array([s for s, _ in results], dtype=np.float64)
    if bonus is not None:
        scores = scores + bonus
    order = np.argsort(-scores, kind="stable")
    return Reranked(order, scores[order], [results[i][1] for i in order])
