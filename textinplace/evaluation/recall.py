"""Recall@K with same-floor, within-threshold positives (pure functions over arrays)."""

from __future__ import annotations

import csv
from collections.abc import Collection, Sequence
from pathlib import Path

import numpy as np
import scipy.stats

from textinplace.datasets.layout import LayoutError, Pose

METHODS = {  # the rankings an evaluation reports: result key -> what it is
    "vpr": "VPR",
    "rerank": "re-ranked",
    "rerank_stream_exclusions": "re-ranked, stream's exclusions",
    "stream": "stream",
}


def positives(database: Sequence[Pose], queries: Sequence[Pose], threshold_m: float = 10.0) -> list[np.ndarray]:
    """For each query, the database indices on its floor within ``threshold_m`` metres."""
    db_xy = np.array([(p.x, p.y) for p in database], dtype=np.float64).reshape(-1, 2)
    db_floor = np.array([p.floor for p in database])
    result = []
    for query in queries:
        distance = np.hypot(db_xy[:, 0] - query.x, db_xy[:, 1] - query.y)
        result.append(np.flatnonzero((db_floor == query.floor) & (distance <= threshold_m)))
    return result


def recall_at(
    rankings: Sequence[np.ndarray], positive_sets: Sequence[np.ndarray], ks: Sequence[int]
) -> dict[str, float]:
    """Percent of queries with a positive among their first k retrieved, for each k.

    Args:
        rankings: per query, database indices best first.
        positive_sets: per query, the positive database indices (queries with none count as misses).
    """
    if len(rankings) != len(positive_sets):
        raise ValueError(f"{len(rankings)} rankings for {len(positive_sets)} queries")
    if not rankings:
        return {f"R@{k}": 0.0 for k in ks}
    first_hit = []
    for ranking, positive in zip(rankings, positive_sets):
        hits = np.flatnonzero(np.isin(ranking, positive))
        first_hit.append(hits[0] if hits.size else np.inf)
    first = np.array(first_hit)
    return {f"R@{k}": round(float(np.mean(first < k) * 100.0), 2) for k in ks}


def read_exclusion_pairs(path: str | Path) -> list[tuple[str, str]]:
    """The (query file name, database file name) rows of an exclusion CSV; a header row is skipped.

    Raises:
        LayoutError: a missing file or a row without two names.
    """
    path = Path(path)
    if not path.is_file():
        raise LayoutError(f"{path}: exclusion file not found")
    pairs = []
    with path.open(newline="", encoding="utf-8-sig") as handle:
        for line, row in enumerate(csv.reader(handle), start=1):
            if not row or (line == 1 and row[0] in ("query", "query_name")):
                continue
            if len(row) < 2:
                raise LayoutError(f"{path}:{line}: expected 'query name,database name', got {row}")
            pairs.append((row[0].strip(), row[1].strip()))
    return pairs


def read_exclusion_table(path: str | Path, names: set[str], database_names: Sequence[str]) -> dict[str, set[int]]:
    """Image name -> the database indices an exclusion CSV tells it to ignore. The first column may
    name any image of the dataset (a query, or a frame of a query's stream), the second a database image.

    Raises:
        LayoutError: as :func:`read_exclusion_pairs`, or a row naming an image the dataset does not have.
    """
    db_index = {name: i for i, name in enumerate(database_names)}
    table: dict[str, set[int]] = {}
    for image, database in read_exclusion_pairs(path):
        if image not in names or database not in db_index:
            raise LayoutError(f"{path}: ({image}, {database}) does not name an image and a database image here")
        table.setdefault(image, set()).add(db_index[database])
    return table


def read_exclusions(
    path: str | Path, query_names: Sequence[str], database_names: Sequence[str], others: Collection[str] = ()
) -> list[set[int]]:
    """Per query, the database indices an exclusion CSV tells to ignore. Every row must name a query or
    one of ``others`` (the dataset's other images an importer lists, e.g. stream frames; their rows are
    not returned).

    Raises:
        LayoutError: as :func:`read_exclusion_table`.
    """
    table = read_exclusion_table(path, set(query_names) | set(others), database_names)
    return [table.get(name, set()) for name in query_names]


def ranking_auc(confidences: Sequence[float], correct: Sequence[bool]) -> float | None:
    """How well (N,) ``confidences`` order (N,) ``correct`` answers before wrong ones: the chance that a
    right answer is more confident than a wrong one (ties count half; ROC AUC). 1: a threshold separates
    them, 0.5: the confidence says nothing, below 0.5: wrong answers are the surer. None without both."""
    confidence, hit = np.asarray(confidences, dtype=np.float64), np.asarray(correct, dtype=bool)
    if confidence.shape != hit.shape:
        raise ValueError(f"confidences {confidence.shape} and correct {hit.shape}: expected one per answer")
    right, wrong = int(hit.sum()), int((~hit).sum())
    if not right or not wrong:
        return None
    ranks = scipy.stats.rankdata(confidence)  # ties get their mean rank
    return round(float((ranks[hit].sum() - right * (right + 1) / 2) / (right * wrong)), 4)


def precision_recall(confidences: Sequence[float], correct: Sequence[bool], thresholds: Sequence[float]) -> dict:
    """Answers with confidence >= t count as given: per threshold their precision (share correct) and
    recall (correct given answers over all queries, in percent), the most queries answered at 95 %
    precision (the lowest threshold that still reaches it) and the confidence's :func:`ranking_auc`."""
    confidence, hit = np.asarray(confidences, dtype=np.float64), np.asarray(correct, dtype=bool)
    total = max(1, len(hit))

    def at(t: float) -> dict:
        given = confidence >= t
        return {
            "threshold": round(float(t), 4),
            "answered": int(given.sum()),
            "precision": round(100.0 * float(hit[given].mean()), 2) if given.any() else None,
            "recall": round(100.0 * float((hit & given).sum()) / total, 2),
        }

    best = None
    for t in np.unique(confidence)[::-1]:  # from the most confident down
        point = at(t)
        if point["precision"] is not None and point["precision"] >= 95.0:
            best = point
    return {"curve": [at(t) for t in thresholds], "at_95_precision": best, "auc": ranking_auc(confidence, hit)}
