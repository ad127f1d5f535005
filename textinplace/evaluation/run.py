"""Evaluate a configuration on a dataset in the evaluation layout, like the paper's Tables II and V.

Both sides are indexed into maps under a cache folder (keyed by the model's fingerprint) and reused,
so a second run with other re-ranking options recomputes nothing but the re-ranking, and a run with
another VPR head (aggregator, checkpoint) takes the texts over from a cached map of the same backbone.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from textinplace.api import Extractor, Reranker, image_entries, index_images, known_extractions
from textinplace.config import Config
from textinplace.datasets.layout import load_eval_dataset
from textinplace.evaluation.recall import positives, read_exclusions, recall_at
from textinplace.mapindex import index_label
from textinplace.mapstore import MapStore, indexed_copy


def default_cache_dir(dataset_dir: Path) -> Path:
    """``DATASET/.textinplace`` when writable, else a folder under ``~/.cache/textinplace``."""
    local = dataset_dir / ".textinplace"
    if os.access(dataset_dir, os.W_OK) or local.is_dir():
        return local
    digest = hashlib.sha256(str(dataset_dir.resolve()).encode()).hexdigest()[:12]
    return Path.home() / ".cache" / "textinplace" / f"{dataset_dir.name}-{digest}"


def evaluate(
    dataset_dir: str | Path,
    config: Config | None = None,
    threshold_m: float = 10.0,
    recall_values: Sequence[int] = (1, 5, 10),
    exclude: str | Path | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Recall@K per floor and overall, VPR alone and re-ranked, and the latency per stage.

    Returns the dictionary written by ``textinplace eval --json`` (recalls in percent, latency in ms
    per query), with a ``per_query`` list for reports.
    """
    config = config or Config()
    dataset_dir = Path(dataset_dir)
    dataset = load_eval_dataset(dataset_dir)
    entries = {side: image_entries(dataset_dir / side) for side in ("database", "queries")}
    cache = Path(cache_dir) if cache_dir else default_cache_dir(dataset_dir)
    extractor = Extractor(config.model)
    fingerprint = config.model.fingerprint()
    stores = {}
    for side, side_entries in entries.items():
        store = MapStore.create(cache / f"{side}-{fingerprint}", extractor.model, extractor.descriptor_dim)
        todo = [e for e in side_entries if e.key not in store]
        known = known_extractions(sorted(cache.glob(f"{side}-*")), config.model) if todo else None
        index_images(store, extractor, todo, progress=progress, desc=f"indexing {side}", known=known)
        stores[side] = store
    if config.index.kind != "flat":  # a copy of the cached database map with that index: no extraction
        flat = stores["database"]
        copy = cache / f"database-{fingerprint}-{index_label(config.index)}"
        stores["database"] = indexed_copy(flat, copy, config.index)
        flat.close()
    db_records = stores["database"].records()
    query_records = stores["queries"].records()
    db_position = {r.key: i for i, r in enumerate(db_records)}
    query_position = {r.key: i for i, r in enumerate(query_records)}
    db_keys = [e.key for e in entries["database"]]
    query_keys = [e.key for e in entries["queries"]]
    # map positions of this dataset's images (a cache may hold more, from an earlier, larger folder)
    db_rows = np.array([db_position[k] for k in db_keys])
    row_to_db = {row: i for i, row in enumerate(db_rows)}
    excluded = (
        read_exclusions(exclude, [Path(k).name for k in query_keys], [Path(k).name for k in db_keys])
        if exclude
        else [set() for _ in query_keys]
    )
    positive_sets = positives(dataset.database_poses, dataset.query_poses, threshold_m)
    reranker = Reranker(config.rerank, [db_records[r] for r in db_rows], cache)
    query_descriptors = stores["queries"].descriptors()[[query_position[k] for k in query_keys]]

    top_k = max(config.rerank.top_k, max(recall_values))
    widest = max((len(e) for e in excluded), default=0)
    start = time.perf_counter()
    found, _ = stores["database"].search(query_descriptors, top_k + widest + (len(db_records) - len(db_rows)))
    retrieval_s = (time.perf_counter() - start) / max(1, len(query_keys))

    vpr_rankings, rerank_rankings, per_query, rerank_s = [], [], [], []
    for q, key in enumerate(query_keys):
        ranking = [row_to_db[r] for r in found[q] if r in row_to_db and row_to_db[r] not in excluded[q]]
        ranking = np.array(ranking[:top_k], dtype=np.int64)
        record = query_records[query_position[key]]
        tick = time.perf_counter()
        query_texts, reranked = reranker(record.texts, ranking)
        rerank_s.append(time.perf_counter() - tick)
        new_ranking = ranking[reranked.order]
        vpr_rankings.append(ranking)
        rerank_rankings.append(new_ranking)
        per_query.append(
            {
                "query": key,
                "floor": dataset.query_poses[q].floor,
                "query_texts": query_texts,
                "vpr_top1": db_keys[ranking[0]],
                "rerank_top1": db_keys[new_ranking[0]],
                "vpr_correct": bool(np.isin(ranking[:1], positive_sets[q]).any()),
                "rerank_correct": bool(np.isin(new_ranking[:1], positive_sets[q]).any()),
                "matched_texts": reranked.matched[0] if len(reranked.matched) else [],
                "vpr_top1_texts": reranker.database_texts[ranking[0]],
                "rerank_top1_texts": reranker.database_texts[new_ranking[0]],
            }
        )

    results = {}
    floors = sorted({p.floor for p in dataset.query_poses})
    groups = [("all", np.arange(len(query_keys)))]
    groups += [(f"floor {f}", np.flatnonzero([p.floor == f for p in dataset.query_poses])) for f in floors]
    for name, members in groups:
        results[name] = {
            "num_queries": int(len(members)),
            "vpr": recall_at([vpr_rankings[i] for i in members], [positive_sets[i] for i in members], recall_values),
            "rerank": recall_at(
                [rerank_rankings[i] for i in members], [positive_sets[i] for i in members], recall_values
            ),
        }
    stage_ms = {
        stage: 1000.0 * float(np.mean([query_records[query_position[k]].seconds.get(stage, 0.0) for k in query_keys]))
        for stage in ("extraction", "sts")
    }
    for store in stores.values():
        store.close()
    return {
        "dataset": str(dataset_dir),
        "num_queries": len(query_keys),
        "num_database": len(db_keys),
        "threshold_m": threshold_m,
        "exclude": str(exclude) if exclude else None,
        "queries_with_text": int(sum(bool(p["query_texts"]) for p in per_query)),
        "queries_without_positive": int(sum(len(p) == 0 for p in positive_sets)),
        "config": config.to_dict(),
        "results": results,
        "latency_ms": {
            "extraction": round(stage_ms["extraction"], 2),
            "retrieval": round(1000.0 * retrieval_s, 3),
            "sts": round(stage_ms["sts"], 2),
            "rerank": round(1000.0 * float(np.mean(rerank_s)) if rerank_s else 0.0, 3),
        },
        "per_query": per_query,
    }
