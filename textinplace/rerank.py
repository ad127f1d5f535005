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
    carried: Sequence[tuple[float, Sequence[str]]] = (),
) -> Reranked:
    """Sort candidates by text score, highest first; a stable sort, so ties keep the VPR order.

    Args:
        query_texts: the query's filtered, normalised texts. Empty (and nothing carried, no bonus): the
            VPR order is kept.
        candidate_texts: each VPR candidate's filtered texts, in VPR order.
        score: a function from :mod:`textinplace.text.scores`.
        bonus: (K,) added to the text scores (e.g. the map-learned floor evidence), or None.
        carried: (weight, texts) of earlier frames of a stream; each adds ``weight`` times its score.
    """
    count = len(candidate_texts)
    sets = [(w, t) for w, t in [(1.0, query_texts), *carried] if t]
    if not sets and bonus is None:
        return Reranked(np.arange(count), np.zeros(count), [[] for _ in range(count)])
    scores = np.zeros(count, dtype=np.float64)
    matched: list[list[str]] = [[] for _ in range(count)]
    for weight, texts in sets:
        for i, database in enumerate(candidate_texts):
            if not database:  # every score is 0 against no text
                continue
            value, shared = score(texts, database)
            scores[i] += weight * value
            matched[i] += [t for t in shared if t not in matched[i]]
    if bonus is not None:
        scores = scores + bonus
    order = np.argsort(-scores, kind="stable")
    return Reranked(order, scores[order], [matched[i] for i in order])


def answer_first(answer: Reranked, alternatives: Reranked) -> Reranked:
    """``answer``'s first candidate, then ``alternatives`` in their order without it (both rank the same K).

    A stream's fused ranking puts every candidate on the believed floor first: when the belief is
    wrong, so is its whole top-K. Keeping the fused answer and listing the frame's own ranking after it
    leaves Recall@1 as fused and gives the rest of the list the frame's own hedge over floors.
    """
    if len(answer.order) != len(alternatives.order):
        raise ValueError(f"rankings of {len(answer.order)} and {len(alternatives.order)} candidates")
    if not len(answer.order):
        return answer
    first = answer.order[0]
    rest = np.flatnonzero(alternatives.order != first)
    return Reranked(
        np.concatenate([[first], alternatives.order[rest]]),
        np.concatenate([[answer.scores[0]], alternatives.scores[rest]]),
        [answer.matched[0]] + [alternatives.matched[i] for i in rest],
    )
