"""Evaluate a configuration on a dataset in the evaluation layout, like the paper's Tables II and V.

Both sides are indexed into maps under a cache folder (keyed by the model's fingerprint) and reused,
so a second run with other re-ranking options recomputes nothing but the re-ranking, and a run with
another VPR head (aggregator, checkpoint) takes the texts over from a cached map of the same backbone.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from textinplace.api import (
    Extraction,
    Extractor,
    FloorView,
    Reranker,
    Retrieval,
    image_entries,
    index_images,
    known_extractions,
    rank_one_frame,
)
from textinplace.atomic import write_atomically
from textinplace.config import Config, cache_dir
from textinplace.datasets.layout import load_eval_dataset, parse_pose, read_streams
from textinplace.evaluation.recall import positives, precision_recall, read_exclusion_table, recall_at
from textinplace.images import image_size, load_image
from textinplace.mapindex import index_label
from textinplace.mapstore import DB_FILE, MapStore, indexed_copy
from textinplace.stream import StreamFusion
from textinplace.text.recognizer import MIN_WIDTH
from textinplace.text.spotter import TextBox


def default_cache_dir(dataset_dir: Path) -> Path:
    """``DATASET/.textinplace`` when writable, else a folder under :func:`~textinplace.config.cache_dir`."""
    local = dataset_dir / ".textinplace"
    if os.access(dataset_dir, os.W_OK) or local.is_dir():
        return local
    digest = hashlib.sha256(str(dataset_dir.resolve()).encode()).hexdigest()[:12]
    return cache_dir() / f"{dataset_dir.name}-{digest}"


CONFIDENCE_THRESHOLDS = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95)


def evaluate(
    dataset_dir: str | Path,
    config: Config | None = None,
    threshold_m: float = 10.0,
    recall_values: Sequence[int] = (1, 5, 10),
    exclude: str | Path | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    stream: bool = False,
    stream_texts: Mapping[str | tuple[str, str], Sequence[TextBox]] | None = None,
    stream_heights: bool = False,
) -> dict:
    """Recall@K per floor and overall, VPR alone and re-ranked, and the latency per stage.

    With ``stream``, each query is also answered after the frames of its stream (``DATASET/streams.csv``,
    :func:`~textinplace.datasets.layout.read_streams`) through :class:`~textinplace.stream.StreamFusion`
    (``results[group]["stream"]``). No frame of a query's stream may answer it: every retrieval in that
    stream (its frames' and the query's) leaves out the stream's database frames, the query's exclusions
    and each frame's own rows of the ``exclude`` CSV.

    ``stream_texts``: key -> the texts of a stream's frames after its first (the query included) as a
    stream reads them when not as the map was read (coarse to fine, ``StreamConfig.read_coarse_side``; its
    short lines at their own width, ``read_line_width``);
    a key (query key, frame key) gives that query's stream its own reading of the frame (carried lines,
    which depend on the frames before it, ``StreamConfig.read_carry``);
    the stream rows use them, the single-frame rows keep the cached texts. None: the frames a stream reads
    otherwise than the map are read so here (:func:`stream_read_texts`, cached).

    ``stream_heights``: every frame of a stream (the query included) gives the camera's height, as a
    robot with an odometry height or a barometer knows it, made from the frame's true floor:
    ``floor * StreamConfig.floor_height_m`` plus a Gaussian error drawn from the frame's key, so that a
    change between two frames errs by ``height_error_m`` (:func:`simulated_height`). Only its changes
    reach the fusion, never the floor itself.

    Leave-out: everything a query's answer uses that is learned from the map (the idf filter, the
    floor evidence, which texts a stream carries) is learned without the images that query (or its
    stream) may not retrieve (:meth:`~textinplace.api.Reranker.without`), so that a text seen only in
    excluded frames cannot vote for the right floor.

    Raises:
        ValueError: ``stream`` with ``read_carry`` and no ``stream_texts``.

    Returns the dictionary written by ``textinplace eval --json`` (recalls in percent, latency in ms
    per query), with a ``per_query`` list for reports and ``calibration`` (precision and recall of the
    answers by confidence).
    """
    config = config or Config()
    if stream and config.stream.read_carry and stream_texts is None:
        raise ValueError(
            "evaluate does not read a stream with carried lines (StreamConfig.read_carry) itself, and the "
            "stream rows would then be of another reading: pass each query's own readings as stream_texts "
            "(benchmarks/stream_cost.py's measure_carried), or evaluate with read_carry off"
        )
    dataset_dir = Path(dataset_dir)
    dataset = load_eval_dataset(dataset_dir)
    streams = read_streams(dataset_dir) if stream else {}
    sides = ["database", "queries"] + (
        ["stream"] if any(s == "stream" for f in streams.values() for s, _ in f.frames) else []
    )
    entries = {side: image_entries(dataset_dir / side) for side in sides}
    if "stream" in entries:  # only the frames some stream uses
        used = {k for f in streams.values() for s, k in f.frames if s == "stream"}
        entries["stream"] = [e for e in entries["stream"] if e.key in used]
    cache = Path(cache_dir) if cache_dir else default_cache_dir(dataset_dir)
    fingerprint = config.model.fingerprint()
    extractor: list[Extractor] = []  # the networks load only when an image must be indexed

    def networks() -> Extractor:
        if not extractor:
            extractor.append(Extractor(config.model))
        return extractor[0]

    stores = {}
    for side, side_entries in entries.items():
        folder = cache / f"{side}-{fingerprint}"
        dim = 0 if (folder / DB_FILE).is_file() else networks().descriptor_dim  # an existing map knows its own
        store = MapStore.create(folder, config.model, dim)
        todo = [e for e in side_entries if e.key not in store]
        if todo:
            known = known_extractions(sorted(cache.glob(f"{side}-*")), config.model)
            index_images(store, networks(), todo, progress=progress, desc=f"indexing {side}", known=known)
        stores[side] = store
    if config.index.kind != "flat":  # a copy of the cached database map with that index: no extraction
        flat = stores["database"]
        copy = cache / f"database-{fingerprint}-{index_label(config.index)}"
        stores["database"] = indexed_copy(flat, copy, config.index)
        flat.close()
    records = {side: store.records() for side, store in stores.items()}
    position = {side: {r.key: i for i, r in enumerate(side_records)} for side, side_records in records.items()}
    db_keys = [e.key for e in entries["database"]]
    query_keys = [e.key for e in entries["queries"]]
    # map positions of this dataset's images (a cache may hold more, from an earlier, larger folder)
    db_rows = np.array([position["database"][k] for k in db_keys])
    row_to_db = {row: i for i, row in enumerate(db_rows)}
    db_index = {k: i for i, k in enumerate(db_keys)}
    all_names = {Path(e.key).name for side_entries in entries.values() for e in side_entries}
    table = read_exclusion_table(exclude, all_names, [Path(k).name for k in db_keys]) if exclude else {}
    excluded = [table.get(Path(k).name, set()) for k in query_keys]
    positive_sets = positives(dataset.database_poses, dataset.query_poses, threshold_m)
    db_records = [records["database"][r] for r in db_rows]
    reranker = Reranker(config.rerank, db_records, cache)
    view = FloorView.of([r.pose for r in db_records])
    descriptors = {side: store.descriptors() for side, store in stores.items()}

    def describe(side: str, key: str) -> tuple[np.ndarray, list]:
        """A cached image's (D,) descriptor and texts."""
        row = position[side][key]
        return descriptors[side][row], records[side][row].texts

    reread = stream_texts or {}
    read_otherwise = config.stream.read_coarse_side or config.stream.read_line_width != MIN_WIDTH
    if stream and stream_texts is None and read_otherwise:  # as a Stream reads them
        paths = {(side, e.key): e.path for side, side_entries in entries.items() for e in side_entries}
        walks = {k: [*(streams[k].frames if k in streams else ()), ("queries", k)] for k in query_keys}
        reread = stream_read_texts(walks, paths, config, cache, networks, progress)

    stream_excluded = []
    for q, key in enumerate(query_keys):
        frames = streams[key].frames if key in streams else ()
        widened = set(excluded[q]) | {db_index[k] for s, k in frames if s == "database"}
        for _, frame_key in frames:
            widened |= table.get(Path(frame_key).name, set())
        stream_excluded.append(widened)

    top_k = max(config.rerank.top_k, max(recall_values))
    widest = max((len(e) for e in stream_excluded + excluded), default=0)
    search_k = top_k + widest + (len(records["database"]) - len(db_rows))

    def retrieve(vectors: np.ndarray, leave_out: list[set[int]]) -> list[Retrieval]:
        """Per (Q, D) row, the top-K in this dataset's database, leaving out ``leave_out[q]``."""
        found, distances = stores["database"].search(vectors, search_k)
        out = []
        for row, dist, drop in zip(found, distances, leave_out):
            keep = [(row_to_db[r], d) for r, d in zip(row, dist) if r in row_to_db and row_to_db[r] not in drop]
            keep = keep[:top_k]
            out.append(Retrieval(np.array([i for i, _ in keep], np.int64), np.array([d for _, d in keep])))
        return out

    query_descriptors = descriptors["queries"][[position["queries"][k] for k in query_keys]]
    start = time.perf_counter()
    retrievals = retrieve(query_descriptors, excluded)
    retrieval_s = (time.perf_counter() - start) / max(1, len(query_keys))

    vpr_rankings, rerank_rankings, stream_rankings, single_rankings = [], [], [], []
    per_query, rerank_s, fusion_s = [], [], []
    for q, key in enumerate(query_keys):
        ranking = retrievals[q].indices
        record = records["queries"][position["queries"][key]]
        left_out = reranker.without(excluded[q])  # nothing it uses is learned from images it may not retrieve
        tick = time.perf_counter()
        query_texts, reranked, single_posterior = rank_one_frame(
            left_out, view, retrievals[q], record.texts, config.stream
        )
        rerank_s.append(time.perf_counter() - tick)
        new_ranking = ranking[reranked.order]
        vpr_rankings.append(ranking)
        rerank_rankings.append(new_ranking)
        entry = {
            "query": key,
            "floor": dataset.query_poses[q].floor,
            "query_texts": query_texts,
            "vpr_top1": db_keys[ranking[0]],
            "rerank_top1": db_keys[new_ranking[0]],
            "vpr_correct": bool(np.isin(ranking[:1], positive_sets[q]).any()),
            "rerank_correct": bool(np.isin(new_ranking[:1], positive_sets[q]).any()),
            "rerank_confidence": view.confidence(retrievals[q], int(new_ranking[0]), single_posterior, config.stream),
            "matched_texts": reranked.matched[0] if len(reranked.matched) else [],
            "vpr_top1_texts": left_out.database_texts[ranking[0]],
            "rerank_top1_texts": left_out.database_texts[new_ranking[0]],
        }
        if stream:
            fused_ranking, single_ranking, fields = _run_stream(
                key,
                streams.get(key),
                stream_excluded[q],
                describe,
                retrieve,
                reranker.without(stream_excluded[q]),
                view,
                config,
                reread,
                stream_heights,
            )
            fusion_s.append(fields.pop("fusion_s"))
            stream_rankings.append(fused_ranking)
            single_rankings.append(single_ranking)
            entry.update(
                fields,
                stream_top1=db_keys[fused_ranking[0]],
                stream_correct=bool(np.isin(fused_ranking[:1], positive_sets[q]).any()),
                stream_excluded=sorted(db_keys[i] for i in stream_excluded[q]),
            )
        per_query.append(entry)

    results = {}
    floors = sorted({p.floor for p in dataset.query_poses})
    groups = [("all", np.arange(len(query_keys)))]
    groups += [(f"floor {f}", np.flatnonzero([p.floor == f for p in dataset.query_poses])) for f in floors]
    methods = {"vpr": vpr_rankings, "rerank": rerank_rankings}
    if stream:  # and one frame re-ranked under the stream's exclusions, to tell the fusion's gain from the protocol's
        methods |= {"stream": stream_rankings, "rerank_stream_exclusions": single_rankings}
    for name, members in groups:
        results[name] = {"num_queries": int(len(members))} | {
            method: recall_at([rankings[i] for i in members], [positive_sets[i] for i in members], recall_values)
            for method, rankings in methods.items()
        }
    calibration = {
        method: precision_recall(
            [p[f"{method}_confidence"] for p in per_query],
            [p[f"{method}_correct"] for p in per_query],
            CONFIDENCE_THRESHOLDS,
        )
        for method in ("rerank", "stream")
        if method != "stream" or stream
    }
    stage_ms = {
        stage: 1000.0
        * float(np.mean([records["queries"][position["queries"][k]].seconds.get(stage, 0.0) for k in query_keys]))
        for stage in ("extraction", "sts")
    }
    for store in stores.values():
        store.close()
    latency = {
        "extraction": round(stage_ms["extraction"], 2),
        "retrieval": round(1000.0 * retrieval_s, 3),
        "sts": round(stage_ms["sts"], 2),
        "rerank": round(1000.0 * float(np.mean(rerank_s)) if rerank_s else 0.0, 3),
    }
    if stream:
        latency["fusion"] = round(1000.0 * float(np.mean(fusion_s)) if fusion_s else 0.0, 3)
    reads = [read for p in per_query for read in p.get("stream_reads", ())]
    return {
        "dataset": str(dataset_dir),
        "num_queries": len(query_keys),
        "num_database": len(db_keys),
        "threshold_m": threshold_m,
        "exclude": str(exclude) if exclude else None,
        "stream": stream,
        "stream_frames_read": {"frames": len(reads), "read": int(sum(reads))} if stream else None,
        "floors": list(view.floors),
        "queries_with_text": int(sum(bool(p["query_texts"]) for p in per_query)),
        "queries_without_positive": int(sum(len(p) == 0 for p in positive_sets)),
        "config": config.to_dict(),
        "results": results,
        "calibration": calibration,
        "latency_ms": latency,
        "per_query": per_query,
    }


def stream_read_texts(
    walks: Mapping[str, Sequence[tuple[str, str]]],
    paths: Mapping[tuple[str, str], Path],
    config: Config,
    cache: Path,
    networks,
    progress: bool = False,
) -> dict[str, list[TextBox]]:
    """Key -> the texts of every frame a stream reads otherwise than the map is read, as
    :class:`~textinplace.stream.Stream` reads it: a frame whose size and place in its stream
    :meth:`~textinplace.config.StreamConfig.coarse_side_for` sends to a coarse pass (its first frame only
    with ``read_coarse_first``), and with ``read_line_width`` under 320 every frame (its short lines at
    about their own width). Read once and kept by image in ``cache/coarse-FINGERPRINT.json`` (written
    whole each time, so a stopped run resumes).

    ``walks``: query key -> its stream's frames, then the query, as (side, key); ``paths``: (side, key) ->
    image file of every frame and query; ``networks``: () -> the :class:`Extractor` to read with.
    """
    detector_side, width, sizes, wanted = config.model.det_side, config.stream.read_line_width, {}, {}
    for frames in walks.values():
        for position, frame in enumerate(frames):
            if frame not in sizes:
                sizes[frame] = image_size(paths[frame])
            coarse = config.stream.coarse_side_for(sizes[frame], detector_side, first=position == 0)
            if coarse or width != MIN_WIDTH:
                wanted[frame] = coarse  # the same side wherever the frame stands in a stream
    if not wanted:
        return {}
    file = cache / f"coarse-{config.model.fingerprint()}.json"
    done = json.loads(file.read_text()) if file.is_file() else {}
    narrow = "" if width == MIN_WIDTH else f"lines{width}/"  # caches made before read_line_width keep their names
    name = {frame: f"{narrow}{coarse}/{frame[0]}/{frame[1]}" for frame, coarse in wanted.items()}
    todo = [frame for frame in wanted if name[frame] not in done]
    for count, frame in enumerate(tqdm(todo, desc="reading stream frames", disable=not progress), start=1):
        blank = Extraction(np.empty(0), [], {"sts": 0.0})
        read = networks().read(load_image(paths[frame]), blank, wanted[frame], line_width=width)
        done[name[frame]] = [t.to_dict() for t in read.texts]
        if count % 100 == 0 or count == len(todo):
            write_atomically(file, lambda tmp: Path(tmp).write_text(json.dumps(done)))
    return {key: [TextBox.from_dict(t) for t in done[name[side, key]]] for side, key in wanted}


def simulated_height(key: str, floor_height_m: float, error_m: float) -> float:
    """The camera's height (m) at the frame ``key`` (a name carrying its pose) as a robot's odometry would
    give it: its floor times ``floor_height_m``, plus a Gaussian error seeded by the key, of ``error_m`` /
    sqrt(2) so that the change between two frames errs by ``error_m`` (``StreamConfig.height_error_m``)."""
    seed = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
    error = float(np.random.default_rng(seed).normal(0.0, error_m / np.sqrt(2.0)))
    return parse_pose(key).floor * floor_height_m + error


def _run_stream(key, frames, leave_out, describe, retrieve, reranker, view, config, reread, heights=False):
    """Feed one query's stream frames, then the query, through a fresh :class:`StreamFusion` over
    ``reranker`` (the map's, without the stream's left-out images); the frames after the first (with
    ``read_coarse_first`` or a ``read_line_width`` under 320 the first too) with their texts in ``reread``
    where they are there (keyed by
    (query key, frame key), else by frame key);
    with ``heights``, each with its :func:`simulated_height`.

    Returns (the query's fused ranking (K,), its single-frame re-ranked ranking (K,) under the same
    exclusions, the per-query fields: ``stream_frames`` (keys), ``stream_posteriors`` (the floor
    posterior after each frame and the query), ``stream_confidence``, ``stream_support`` (the frames
    that supported the answer), ``stream_reads`` (whether the read policy read each frame and the
    query), ``stream_starts`` (with ``read_ahead="start"``, whether its read started beside the VPR
    branch, wanted or not), ``stream_telling_frames`` (how many of them read a text that tells a floor of the map,
    learned without the left-out images), ``stream_floor_texts`` (per frame and the query: [those texts, the
    floor they vote for most, None without any]) and ``fusion_s`` (the fusion's seconds per frame))."""
    fusion = StreamFusion(reranker, view, config.stream)
    items = [(side, k, -seconds) for (side, k), seconds in zip(frames.frames, frames.seconds)] if frames else []
    items.append(("queries", key, 0.0))
    vectors, texts = zip(*(describe(side, k) for side, k, _ in items))
    # a stream's first frame is read otherwise than the map when coarse (read_coarse_first) or narrow
    first_read = config.stream.read_coarse_first or config.stream.read_line_width != MIN_WIDTH
    streamed = [
        reread.get((key, k), reread.get(k, t)) if position or first_read else t
        for position, ((_, k, _), t) in enumerate(zip(items, texts))
    ]
    retrievals = retrieve(np.stack(vectors), [leave_out] * len(items))
    posteriors, seconds = [], 0.0
    reads, starts, floor_texts = [], [], []  # what the read policy reads (a frame it leaves unread gives no text)
    storey, error = config.stream.floor_height_m, config.stream.height_error_m
    for (_, frame_key, timestamp), retrieval, frame_texts in zip(items, retrievals, streamed):
        height = simulated_height(frame_key, storey, error) if heights else None
        tick = time.perf_counter()
        starts.append(fusion.starts_read(timestamp))
        reads.append(fusion.wants_text(retrieval, timestamp))
        texts_read = frame_texts if reads[-1] else []
        fused = fusion.observe(frame_key, timestamp, retrieval, texts_read, read=reads[-1], height_m=height)
        seconds += time.perf_counter() - tick
        posteriors.append([round(float(p), 4) for p in fused.posterior])
        told = fusion.memory[-1].texts  # the texts of this frame that tell a floor
        votes = reranker.floor_evidence.votes(told) if told else {}
        floor_texts.append([list(told), int(max(votes, key=votes.get)) if votes else None])
    ranking = retrievals[-1].indices[fused.reranked.order]
    single = retrievals[-1].indices[rank_one_frame(reranker, view, retrievals[-1], texts[-1], config.stream)[1].order]
    return (
        ranking,
        single,
        {
            "stream_frames": [k for _, k, _ in items[:-1]],
            "stream_posteriors": posteriors,
            "stream_confidence": view.confidence(retrievals[-1], int(ranking[0]), fused.posterior, config.stream),
            "stream_support": fused.support,
            "stream_reads": reads,
            "stream_starts": starts,
            "stream_telling_frames": sum(bool(texts) for texts, _ in floor_texts),
            "stream_floor_texts": floor_texts,
            "fusion_s": seconds / len(items),
        },
    )
