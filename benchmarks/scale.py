"""Maps past one building: search time, memory and recall of each index type at 10^4 - 10^6 images,
and what removing images costs.

    TEXTINPLACE_WORK=/work/runs/benchmarks python benchmarks/scale.py --size 100000 --index ivfpq --json out.json
    python benchmarks/scale.py --smoke      # tiny generated data, 2,000 images, ivfpq, in seconds

The map is the IE Tower dev database (its real descriptors and texts, from the cached evaluation maps
under WORK/ie-tower/.textinplace, opened read-only) plus distractors up to ``--size``: descriptors drawn
from a Gaussian fitted to the real database descriptors (mean and the top principal directions, plus
isotropic noise of the remaining variance), re-normalised to unit length, each with the texts and floor
of a random real database image at a pose 10 km away (never a positive). The queries are the 212 real
queries, with the positives and the +-5 own-video exclusions of ``textinplace.evaluation.run``. The flat
reference is the exact k-NN over the same descriptors. The generated descriptors and each index type's
map are kept under WORK/scale/N and reused.

Removal (``--remove-share``, default 1 %, compressed indexes): a copy of the map loses that share of its
images, chosen at random (seed 1), by :meth:`MapStore.remove` (timed): searched with the removed
positions skipped, then compacted (timed) and searched again, then compared with a map rebuilt from
scratch over the kept images (trained anew: ``indexed_copy``, timed). Recall is over the kept images
(a removed positive no longer counts), against the exact k-NN of the kept images and the rebuilt map.

``--smoke`` (benchmarks/common.py): instead of IE Tower, 200 generated "real" images (50 places, 4 floors,
door-plate texts) and 40 queries, D = 32, small quantisers, 2,000 images, ivfpq, results to
RESULTS/scale_smoke.json: the whole run in seconds (tests/test_benchmarks.py).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np
from common import RESULTS, WORK, arguments, machine, markdown_table, require

from textinplace.api import Reranker, image_entries
from textinplace.config import IndexConfig, ModelConfig, RerankConfig
from textinplace.datasets.layout import Pose, load_eval_dataset
from textinplace.evaluation.recall import positives, read_exclusions, recall_at
from textinplace.mapstore import MapRecord, MapStore, indexed_copy
from textinplace.text.spotter import TextBox

DATASET = WORK / "ie-tower"
CHUNK = 50_000
COMPONENTS = 256
K = 100
SMOKE_INDEX = {"code_bytes": 8, "min_train": 256, "nlist": 16, "opq_iterations": 2, "max_train": 2000}


@dataclass
class Real:
    """The real part of the map and its queries: database records (R,) with descriptors (R, D), query
    descriptors (Q, D) with their texts, per query the database rows excluded and the positive rows."""

    records: list[MapRecord]
    descriptors: np.ndarray
    queries: np.ndarray
    query_texts: list[list[TextBox]]
    excluded: list[set[int]]
    positives: list[np.ndarray]


def ie_tower() -> Real:
    """IE Tower dev from the cached evaluation maps, with the +-5 own-video exclusions."""
    fingerprint = ModelConfig().fingerprint()
    cache = require(DATASET / ".textinplace")
    database, query_map = (MapStore.open(require(cache / f"{side}-{fingerprint}")) for side in ("database", "queries"))
    dataset = load_eval_dataset(DATASET)
    db_keys = [e.key for e in image_entries(DATASET / "database")]
    query_keys = [e.key for e in image_entries(DATASET / "queries")]
    db_position = {r.key: i for i, r in enumerate(database.records())}
    query_position = {r.key: i for i, r in enumerate(query_map.records())}
    queries = np.ascontiguousarray(query_map.descriptors()[[query_position[k] for k in query_keys]], np.float32)
    db_names = [Path(k).name for k in db_keys]  # the importer's stream frames (rows too) are database images
    return Real(
        database.records([db_position[k] for k in db_keys]),  # row i = database entry i
        database.descriptors()[[db_position[k] for k in db_keys]],
        queries,
        [r.texts for r in query_map.records([query_position[k] for k in query_keys])],
        read_exclusions(DATASET / "exclude_window5.csv", [Path(k).name for k in query_keys], db_names, db_names),
        positives(dataset.database_poses, dataset.query_poses, 10.0),
    )


def smoke() -> Real:
    """200 generated images of 50 places 10 m apart (4 views each, floor = place % 4, a door plate each)
    and 40 queries near 40 places (D = 32): seconds for the whole benchmark."""
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(50, 32))

    def unit(x: np.ndarray) -> np.ndarray:
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)

    def plate(place: int) -> list[TextBox]:
        return [TextBox(f"{place % 4}{place:02d}", 0.9, ((0, 0), (10, 0), (10, 5), (0, 5)))]

    places, asked = np.arange(200) // 4, rng.choice(50, 40)
    poses = [Pose(10.0 * p, 0.0, int(p % 4), None) for p in places]
    records = [MapRecord(f"db/{i}", "", pose, plate(p), {}) for i, (p, pose) in enumerate(zip(places, poses))]
    query_poses = [Pose(10.0 * p, 0.0, int(p % 4), None) for p in asked]
    return Real(
        records,
        unit(centres[places] + 0.3 * rng.normal(size=(200, 32))),
        unit(centres[asked] + 0.3 * rng.normal(size=(40, 32))),
        [plate(p) for p in asked],
        [set() for _ in asked],
        positives(poses, query_poses, 10.0),
    )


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
    parser.add_argument("--remove-share", type=float, default=0.01, help="share of the map removed (0: none)")
    args = arguments(parser, size=2000, index="ivfpq", json=RESULTS / "scale_smoke.json")
    if args.collect:
        runs = [json.loads(p.read_text()) for p in args.collect]
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / "scale.json").write_text(json.dumps(runs, indent=1))
        (RESULTS / "scale.md").write_text(table(runs) + "\n")
        print(table(runs))
        return
    if not (args.size and args.index and args.json):
        parser.error("--size, --index and --json are needed (or --collect)")

    data = smoke() if args.smoke else ie_tower()
    real_records, real, queries, query_texts = data.records, data.descriptors, data.queries, data.query_texts
    excluded, positive_sets = data.excluded, data.positives
    widest = max(len(e) for e in excluded)

    size = max(args.size, len(real))
    root = WORK / "scale" / str(size)
    rows = generate(root, real, size)
    source = np.concatenate([np.arange(len(real)), np.random.default_rng(0).integers(0, len(real), size - len(real))])
    exact = exact_knn(root, rows, queries, K + widest)

    settings = SMOKE_INDEX if args.smoke else {"code_bytes": args.code_bytes}
    index = IndexConfig(kind=args.index, nprobe=args.nprobe, shortlist=args.shortlist, **settings)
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
    removal = None
    if args.index != "flat" and args.remove_share > 0:
        removal = measure_removal(root, index, exact, queries, K + widest, args.remove_share, recalls)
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
        "removal": removal,
        "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "search_threads": args.search_threads,
        "load": os.getloadavg(),
        "machine": machine(),
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


def measure_removal(
    root: Path, index: IndexConfig, exact: np.ndarray, queries: np.ndarray, k: int, share: float, recalls
) -> dict:
    """Remove ``share`` of a copy of the map at ``root / index.kind``; time the removal, the search with
    removed positions skipped, the compaction, and a rebuild of the kept images from scratch; recall of
    each over the kept images (rankings in the full map's rows; ``exact`` (Q, >= k) is its exact k-NN).

    Raises:
        RuntimeError: a removed image found by a search (the removal failed).
    """
    copy, rebuilt_dir = root / f"{index.kind}-removal", root / f"{index.kind}-rebuilt"
    for folder in (copy, rebuilt_dir):
        shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(root / index.kind, copy)
    store = MapStore.open(copy)
    size = len(store)
    removed = np.sort(np.random.default_rng(1).choice(size, int(round(share * size)), replace=False))
    kept = np.setdiff1d(np.arange(size), removed)
    keys = [r.key for r in store.records(removed)]

    def searched(map_store: MapStore) -> tuple[np.ndarray, float]:
        """(Q, k) the full map's rows of the answers, and ms per query (K = 100, one at a time)."""
        tick = time.perf_counter()
        for q in queries:
            map_store.search(q[None], K)
        ms = 1000 * (time.perf_counter() - tick) / len(queries)
        found = kept[map_store.search(queries, k)[0]]
        if np.isin(found, removed).any():
            raise RuntimeError(f"{map_store.root}: a search found a removed image")
        return found, ms

    tick = time.perf_counter()
    store.remove(keys, command="benchmarks/scale.py")  # under COMPACT_SHARE: positions skipped, not compacted
    remove_s = time.perf_counter() - tick
    skipped, skipped_ms = searched(store)
    tick = time.perf_counter()
    store.compact(command="benchmarks/scale.py")
    compact_s = time.perf_counter() - tick
    compacted, compacted_ms = searched(store)
    tick = time.perf_counter()
    rebuilt = indexed_copy(store, rebuilt_dir, index)
    rebuilt_s = time.perf_counter() - tick
    from_scratch, rebuilt_ms = searched(rebuilt)
    exact_kept = [e[~np.isin(e, removed)] for e in exact]

    def overlap(found: np.ndarray) -> float:
        return round(float(np.mean([len(set(f[:K]) & set(r[:K])) / K for f, r in zip(found, from_scratch)])), 4)

    result = {
        "removed": len(removed),
        "remove_s": round(remove_s, 3),
        "search_ms_skipping": round(skipped_ms, 3),
        "compact_s": round(compact_s, 2),
        "search_ms_compacted": round(compacted_ms, 3),
        "rebuild_s": round(rebuilt_s, 1),
        "search_ms_rebuilt": round(rebuilt_ms, 3),
        "recall_skipping": recalls(skipped),
        "recall_compacted": recalls(compacted),
        "recall_rebuilt": recalls(from_scratch),
        "recall_flat_kept": recalls(exact_kept),
        "top100_overlap_with_rebuilt": {"skipping": overlap(skipped), "compacted": overlap(compacted)},
    }
    for folder in (copy, rebuilt_dir):  # tens of GB at 10^6: not kept
        shutil.rmtree(folder)
    return result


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
