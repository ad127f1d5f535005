"""Maps past one building: search time, memory and recall of each index type at 10^4 - 10^6 images.

    TEXTINPLACE_WORK=/work/runs/benchmarks python benchmarks/scale.py --size 100000 --index ivfpq --json out.json

The map is the IE Tower dev database (its real descriptors and texts, from the cached evaluation maps
under WORK/ie-tower/.textinplace, opened read-only) plus distractors up to ``--size``: descriptors drawn
from a Gaussian fitted to the real database descriptors (mean and the top principal directions, plus
isotropic noise of the remaining variance), re-normalised to unit length, each with the texts and floor
of a random real database image at a pose 10 km away (never a positive). The queries are the 212 real
queries, with the positives and the +-5 own-video exclusions of ``textinplace.evaluation.run``. The flat
reference is the exact k-NN over the same descriptors. The generated descriptors and each index type's
map are kept under WORK/scale/N and reused.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import faiss
import numpy as np
from common import RESULTS, WORK, machine, markdown_table, require

from textinplace.api import Reranker, image_entries
from textinplace.config import IndexConfig, ModelConfig, RerankConfig
from textinplace.datasets.layout import Pose, load_eval_dataset
from textinplace.evaluation.recall import positives, read_exclusions, recall_at
from textinplace.mapstore import MapRecord, MapStore

DATASET = WORK / "ie-tower"
CHUNK = 50_000
COMPONENTS = 256
K = 100


def real_maps() -> tuple[MapStore, MapStore]:
    fingerprint = ModelConfig().fingerprint()
    cache = require(DATASET / ".textinplace")
    return tuple(MapStore.open(require(cache / f"{side}-{fingerprint}")) for side in ("database", "queries"))


def distractors(real: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, D) unit vectors from a Gaussian fitted to ``real`` (N, D): mean + top principal directions +
    isotropic noise carrying the rest of the variance."""
    mean = real.mean(0)
    _, singular, directions = np.linalg.svd(real - mean, full_matrices=False)
    scales = singular[:COMPONENTS] / np.sqrt(len(real) - 1)
    rest = np.sqrt(max(0.0, (singular[COMPONENTS:] ** 2).sum() / (len(real) - 1) / real.shape[1]))
    rng = np.random.default_rng(seed)
    basis = (scales[:, None] * directions[: len(scales)]).astype(np.float32)
    x = mean.astype(np.float32) + rng.standard_normal((n, len(scales)), dtype=np.float32) @ basis
    x += np.float32(rest) * rng.standard_normal(x.shape, dtype=np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def generate(root: Path, real: np.ndarray, size: int) -> np.memmap:
    """The map's descriptors, real rows first, written once to ``root/descriptors.f32`` in chunks."""
    path = root / "all.f32"
    if not path.is_file() or path.stat().st_size != size * real.shape[1] * 4:
        root.mkdir(parents=True, exist_ok=True)
        with open(path.with_suffix(".tmp"), "wb") as handle:
            handle.write(real.astype(np.float32).tobytes())
            for start in range(len(real), size, CHUNK):
                handle.write(distractors(real, min(CHUNK, size - start), seed=start).tobytes())
        os.replace(path.with_suffix(".tmp"), path)
    return np.memmap(path, dtype=np.float32, mode="r", shape=(size, real.shape[1]))


def exact_knn(root: Path, rows: np.memmap, queries: np.ndarray, k: int) -> np.ndarray:
    """The flat reference (Q, k), computed once over the memory map in chunks."""
    path = root / f"exact-{k}.npy"
    if path.is_file():
        return np.load(path)
    best_d = np.full((len(queries), k), np.inf, np.float32)
    best_i = np.full((len(queries), k), -1, np.int64)
    for start in range(0, len(rows), CHUNK):
        d, i = faiss.knn(queries, np.ascontiguousarray(rows[start : start + CHUNK]), k)
        d, i = np.concatenate([best_d, d], 1), np.concatenate([best_i, i + start], 1)
        order = np.argsort(d, axis=1, kind="stable")[:, :k]
        best_d, best_i = np.take_along_axis(d, order, 1), np.take_along_axis(i, order, 1)
    np.save(path, best_i)
    return best_i


def build(root: Path, rows: np.memmap, real_records: list[MapRecord], source: np.ndarray, index: IndexConfig):
    """The map of ``index`` over ``rows`` with its SQLite rows, added in chunks (training on the way)."""
    existing = (root / "map.sqlite").is_file()
    store = MapStore.create(root, ModelConfig(), rows.shape[1], None if existing else index)
    if store.index.config != index:  # other query-time settings: no retraining (the same index file)
        store.convert(index)
    timing = root / "build_s.json"
    if len(store) == len(rows) and timing.is_file():
        return store, json.loads(timing.read_text())
    start_s = time.perf_counter()
    for start in range(len(store), len(rows), CHUNK):
        stop = min(start + CHUNK, len(rows))
        records = []
        for i in range(start, stop):
            record = real_records[source[i]]
            if i >= len(real_records):
                pose = Pose(record.pose.x + 10_000.0, record.pose.y, record.pose.floor, record.pose.heading)
                record = MapRecord(f"distractor/{i}", "", pose, record.texts, {})
            records.append(record)
        store.add(records, np.ascontiguousarray(rows[start:stop]))
    build_s = time.perf_counter() - start_s
    timing.write_text(json.dumps(build_s))
    return store, build_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int)
    parser.add_argument("--index", choices=("flat", "ivfpq", "hnsw"))
    parser.add_argument("--code-bytes", type=int, default=IndexConfig().code_bytes)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--nprobe", type=int, default=IndexConfig().nprobe)
    parser.add_argument("--shortlist", type=int, default=IndexConfig().shortlist)
    parser.add_argument("--search-threads", type=int, default=1, help="faiss threads while timing the search")
    parser.add_argument("--collect", type=Path, nargs="+", help="runs' JSON files -> results/scale.{json,md}")
    args = parser.parse_args()
    if args.collect:
        runs = [json.loads(p.read_text()) for p in args.collect]
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "scale.json").write_text(json.dumps(runs, indent=1))
        (RESULTS / "scale.md").write_text(table(runs) + "\n")
        print(table(runs))
        return
    if not (args.size and args.index and args.json):
        parser.error("--size, --index and --json are needed (or --collect)")

    database, query_map = real_maps()
    dataset = load_eval_dataset(DATASET)
    db_keys = [e.key for e in image_entries(DATASET / "database")]
    query_keys = [e.key for e in image_entries(DATASET / "queries")]
    db_position = {r.key: i for i, r in enumerate(database.records())}
    query_position = {r.key: i for i, r in enumerate(query_map.records())}
    real_records = database.records([db_position[k] for k in db_keys])  # row i = database entry i
    real = database.descriptors()[[db_position[k] for k in db_keys]]
    queries = np.ascontiguousarray(query_map.descriptors()[[query_position[k] for k in query_keys]], np.float32)
    query_texts = [r.texts for r in query_map.records([query_position[k] for k in query_keys])]
    db_names = [Path(k).name for k in db_keys]  # the importer's stream frames (rows too) are database images
    excluded = read_exclusions(DATASET / "exclude_window5.csv", [Path(k).name for k in query_keys], db_names, db_names)
    positive_sets = positives(dataset.database_poses, dataset.query_poses, 10.0)
    widest = max(len(e) for e in excluded)

    size = max(args.size, len(real))
    root = WORK / "scale" / str(size)
    rows = generate(root, real, size)
    source = np.concatenate([np.arange(len(real)), np.random.default_rng(0).integers(0, len(real), size - len(real))])
    exact = exact_knn(root, rows, queries, K + widest)

    index = IndexConfig(kind=args.index, code_bytes=args.code_bytes, nprobe=args.nprobe, shortlist=args.shortlist)
    if args.index == "flat":  # every descriptor in memory: IndexFlatL2 up to 10^5, streamed from the memory map above
        build_s = None
        if size <= 200_000:
            flat = faiss.IndexFlatL2(rows.shape[1])
            tick = time.perf_counter()
            flat.add(np.ascontiguousarray(rows))
            build_s = time.perf_counter() - tick
            search = lambda q, k: flat.search(q, k)[::-1]  # noqa: E731
        else:
            search = lambda q, k: faiss.knn(q, rows, k)[::-1]  # noqa: E731
        memory_bytes, disk_bytes, found = 4 * rows.shape[1], 4 * rows.shape[1], exact
    else:
        store, build_s = build(root / index.kind, rows, real_records, source, index)
        search = store.search
        found, _ = store.search(queries, K + widest)
        files = {p.name: p.stat().st_size for p in (root / index.kind).iterdir()}
        index_file = next(n for n in files if n.startswith("index-"))
        memory_bytes = files[index_file] / size
        disk_bytes = sum(files.values()) / size
        sqlite_bytes = files["map.sqlite"] / size
    timed = queries if size <= 200_000 or args.index != "flat" else queries[:3]
    faiss.omp_set_num_threads(args.search_threads)  # one query at a time, as a localiser asks
    tick = time.perf_counter()
    for q in timed:
        search(q[None], K)
    search_ms = 1000 * (time.perf_counter() - tick) / len(timed)

    reranker = Reranker(RerankConfig(), [real_records[s] for s in source])

    def recalls(ranked: np.ndarray) -> dict:
        vpr, rerank = [], []
        for q, rows_q in enumerate(ranked):
            ranking = np.array([r for r in rows_q if r >= 0 and r not in excluded[q]][:K], dtype=np.int64)
            vpr.append(ranking)
            rerank.append(ranking[reranker(query_texts[q], ranking)[1].order])
        return {"vpr": recall_at(vpr, positive_sets, (1, 5)), "rerank": recall_at(rerank, positive_sets, (1, 5))}

    overlap = np.mean([len(set(f[:K]) & set(e[:K])) / K for f, e in zip(found, exact)])
    result = {
        "size": size,
        "index": args.index,
        "index_config": index.__dict__,
        "real_database": len(real),
        "queries": len(queries),
        "search_ms": round(search_ms, 3),
        "bytes_per_image": round(memory_bytes, 1),
        "disk_bytes_per_image": round(disk_bytes, 1),
        "sqlite_bytes_per_image": round(sqlite_bytes, 1) if args.index != "flat" else None,
        "build_s": None if build_s is None else round(build_s, 1),
        "recall": recalls(found),
        "recall_flat": recalls(exact),
        "top100_overlap_with_flat": round(float(overlap), 4),
        "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "search_threads": args.search_threads,
        "load": os.getloadavg(),
        "machine": machine(),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


def table(results: list[dict]) -> str:
    """The RESULTS.md table of several runs' JSON."""
    rows = [
        [
            f"{r['size']:,}",
            r["index"],
            r["search_ms"],
            r["bytes_per_image"],
            r["disk_bytes_per_image"],
            r["build_s"] if r["build_s"] is not None else "-",
            f"{r['recall']['vpr']['R@1']} / {r['recall_flat']['vpr']['R@1']}",
            f"{r['recall']['vpr']['R@5']} / {r['recall_flat']['vpr']['R@5']}",
            f"{r['recall']['rerank']['R@1']} / {r['recall_flat']['rerank']['R@1']}",
            r["top100_overlap_with_flat"],
            r["max_rss_mb"],
            " ".join(f"{v:.1f}" for v in r["load"]),
        ]
        for r in results
    ]
    header = [
        "images",
        "index",
        "search ms/query (K=100)",
        "B/image in memory",
        "B/image on disk",
        "build s",
        "VPR R@1 (this / flat)",
        "VPR R@5 (this / flat)",
        "re-ranked R@1 (this / flat)",
        "top-100 overlap",
        "max RSS MB",
        "load 1/5/15 min",
    ]
    return markdown_table(header, rows)


if __name__ == "__main__":
    main()
