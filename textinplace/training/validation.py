"""Recall@K of a VPR branch on an evaluation-layout folder, from cached M1 features.

The same positives (same floor, within the threshold) and exclusions as
:func:`textinplace.evaluation.evaluate` without re-ranking, but each image goes through M1 once for all
epochs and heads: cheap enough to validate after every epoch, and to compare heads that the
``Extractor`` cannot build yet.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from textinplace.datasets.layout import load_eval_dataset
from textinplace.evaluation.recall import positives, read_exclusions, recall_at
from textinplace.training.cache import FeatureCache
from textinplace.vpr.branch import VPRBranch


def branch_forward(branch: VPRBranch, features: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) cached features of the branch's stage -> (B, D) unit-norm descriptors."""
    return branch.aggregator(branch.trunk(features))


@torch.no_grad()
def describe(
    branch: VPRBranch, cache: FeatureCache, paths: list[Path], device: str = "cpu", batch_size: int = 32
) -> np.ndarray:
    """(N, D) float32 descriptors of copy 0 of each image, in eval mode."""
    branch.eval()
    out = []
    for start in range(0, len(paths), batch_size):
        chunk = paths[start : start + batch_size]
        out.append(branch_forward(branch, cache.batch(chunk, [0] * len(chunk)).to(device)).float().cpu().numpy())
    return np.concatenate(out)


class RetrievalSet:
    """An evaluation-layout folder (database/, queries/) with its M1 features cached.

    Args:
        folder: the dataset folder.
        cache: the feature cache of the backbone being trained.
        exclude: an exclusion CSV (query name, database name) as ``evaluate(exclude=...)`` reads it.
        threshold_m: positives are on the query's floor within this distance.
    """

    def __init__(
        self,
        folder: str | Path,
        cache: FeatureCache,
        exclude: str | Path | None = None,
        threshold_m: float = 10.0,
        progress: bool = True,
    ):
        dataset = load_eval_dataset(folder)
        self.cache = cache
        self.database, self.queries = dataset.database, dataset.queries
        cache.ensure(self.database + self.queries, 1, progress, desc=f"caching M1 ({Path(folder).name})")
        self.positives = positives(dataset.database_poses, dataset.query_poses, threshold_m)
        self.excluded = (
            read_exclusions(
                exclude,
                [p.name for p in self.queries],
                [p.name for p in self.database],
                others=[p.name for p in self.database],  # an importer's stream-frame rows name gallery images
            )
            if exclude
            else [set() for _ in self.queries]
        )

    def recall(self, branch: VPRBranch, device: str = "cpu", ks: tuple[int, ...] = (1, 5, 10)) -> dict[str, float]:
        """Recall@K in percent (exact cosine k-NN, excluded pairs removed from each ranking)."""
        database = describe(branch, self.cache, self.database, device)
        queries = describe(branch, self.cache, self.queries, device)
        order = np.argsort(-(queries @ database.T), axis=1, kind="stable")
        rankings = [row[~np.isin(row, list(excluded))] for row, excluded in zip(order, self.excluded)]
        return recall_at(rankings, self.positives, ks)
