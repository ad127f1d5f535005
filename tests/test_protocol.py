"""The evaluation protocols through :func:`evaluate`: exclusion windows, a stream's widened exclusions,
and the leave-out rule (nothing a query uses is learned from images it may not retrieve).

The maps are made by hand in the evaluation's cache (descriptors and texts chosen per image), so each
case is exact and no network loads.
"""

from __future__ import annotations

import csv
import random
from pathlib import Path

import numpy as np
import pytest

from textinplace.api import Reranker
from textinplace.config import Config, RerankConfig, StreamConfig
from textinplace.datasets.layout import Pose, format_name, write_streams
from textinplace.evaluation.recall import precision_recall, ranking_auc
from textinplace.evaluation.run import evaluate
from textinplace.mapstore import MapRecord, MapStore
from textinplace.text.spotter import TextBox

QUAD = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))
DIM = 8


def direction(*weights: float) -> np.ndarray:
    """A unit (DIM,) descriptor from its first few coordinates."""
    vector = np.zeros(DIM, np.float32)
    vector[: len(weights)] = weights
    return vector / np.linalg.norm(vector)


def crafted_dataset(root: Path, sides: dict[str, list[tuple[str, Pose, np.ndarray, list[str]]]]) -> Path:
    """A dataset whose cached maps hold the given (name, pose, descriptor, texts) per side."""
    fingerprint = Config().model.fingerprint()
    for side, images in sides.items():
        (root / side).mkdir(parents=True)
        store = MapStore.create(root / ".textinplace" / f"{side}-{fingerprint}", Config().model, DIM)
        records = []
        for name, pose, _, texts in images:
            file_name = format_name(pose, name)
            (root / side / file_name).write_bytes(b"")  # never read: the map already holds it
            records.append(
                MapRecord(file_name, str(root / side / file_name), pose, [TextBox(t, 0.99, QUAD) for t in texts])
            )
        store.add(records, np.stack([d for _, _, d, _ in images]))
        store.close()
    return root


def name_of(root: Path, side: str, stem: str) -> str:
    return next(p.name for p in (root / side).iterdir() if f"@{stem}@" in p.name)


def write_exclusions(root: Path, pairs: list[tuple[str, str]]) -> Path:
    path = root / "exclude.csv"
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("query_name", "database_name"))
        writer.writerows((name_of(root, qs, q), name_of(root, "database", d)) for qs, q, d in pairs)
    return path


def run(root: Path, exclude: Path | None = None, stream: bool = False, rerank: RerankConfig | None = None) -> dict:
    # the crafted files hold no pixels, so the streams take the maps' texts: no frame read otherwise
    as_the_map = StreamConfig(read_coarse_side=0, read_line_width=320)
    config = Config(rerank=rerank or RerankConfig(top_k=10), stream=as_the_map)
    return evaluate(root, config, recall_values=(1, 5), exclude=exclude, progress=False, stream=stream)


@pytest.fixture
def twin_floors(tmp_path):
    """Floors 4 and 5 look alike. The query (floor 4, x=0) reads "412"; its own video's neighbour ``next4``
    (floor 4, x=0) shows "410", the only text of floor 4 in the map; ``here5`` on floor 5 is the query's
    nearest image; ``here4`` (floor 4, x=5) is its other positive, a little farther."""
    four, five = Pose(0.0, 0.0, 4, 0.0), Pose(0.0, 0.0, 5, 0.0)
    database = [
        ("here5", five, direction(1.0, 0.10), []),
        ("here4", Pose(5.0, 0.0, 4, 0.0), direction(1.0, 0.15), []),
        ("next4", four, direction(1.0, 0.05), ["410"]),
        ("far5", Pose(50.0, 0.0, 5, 0.0), direction(0.2, 1.0), ["510"]),
    ]
    queries = [("query", four, direction(1.0, 0.0), ["412"])]
    return crafted_dataset(tmp_path, {"database": database, "queries": queries})


def test_streams_with_carried_lines_need_their_own_readings(twin_floors):
    carrying = Config(stream=StreamConfig(read_carry=True))
    with pytest.raises(ValueError, match="read_carry"):
        evaluate(twin_floors, carrying, progress=False, stream=True)


def test_the_window_removes_the_querys_neighbours(twin_floors):
    exclusions = write_exclusions(twin_floors, [("queries", "query", "next4"), ("queries", "query", "here4")])
    result = run(twin_floors, exclusions)
    per_query = result["per_query"][0]
    assert result["results"]["all"]["vpr"]["R@5"] == 0.0  # both positives were the query's excluded neighbours
    assert result["results"]["all"]["rerank"]["R@1"] == 0.0
    assert "next4" not in per_query["rerank_top1"] and "here4" not in per_query["rerank_top1"]
    assert run(twin_floors)["results"]["all"]["vpr"]["R@1"] == 100.0  # allowed, next4 is the nearest


def test_a_text_seen_only_in_excluded_frames_votes_for_no_floor(twin_floors):
    # without next4 the map has no floor-4 text: the query's "412" tells nothing, VPR's here5 stays first
    exclusions = write_exclusions(twin_floors, [("queries", "query", "next4")])
    result = run(twin_floors, exclusions)
    assert result["per_query"][0]["rerank_top1"] == name_of(twin_floors, "database", "here5")
    assert result["results"]["all"]["rerank"]["R@1"] == 0.0  # it was 100 when next4's "410" voted
    assert result["per_query"][0]["rerank_confidence"] == pytest.approx(
        run(twin_floors, exclusions, rerank=RerankConfig(top_k=10, floor_weight=0.0))["per_query"][0][
            "rerank_confidence"
        ]
    )  # and the floor belief behind the confidence heard no vote either


@pytest.fixture
def walked(tmp_path):
    """Two queries on floor 4. ``q1`` has a stream: ``s1`` (a stream-only frame, whose own video
    neighbour is ``near4``) and the database image ``plate4`` (floor 4, x=30, showing "405", the only
    floor-4 text of the map). ``q2`` has no stream."""
    four = Pose(0.0, 0.0, 4, 0.0)
    database = [
        ("near4", four, direction(1.0, 0.05), []),
        ("twin5", Pose(0.0, 0.0, 5, 0.0), direction(1.0, 0.10), []),
        ("far4", Pose(5.0, 0.0, 4, 0.0), direction(1.0, 0.30), []),
        ("plate4", Pose(30.0, 0.0, 4, 0.0), direction(0.3, 1.0), ["405"]),
        ("plate5", Pose(30.0, 0.0, 5, 0.0), direction(0.3, 1.0, 0.2), ["505"]),
    ]
    queries = [("q1", four, direction(1.0, 0.0), ["401"]), ("q2", four, direction(1.0, 0.0), ["401"])]
    stream = [("s1", Pose(0.0, 1.0, 4, 0.0), direction(1.0, 0.02), [])]
    root = crafted_dataset(tmp_path, {"database": database, "queries": queries, "stream": stream})
    q1 = name_of(root, "queries", "q1")
    frames = [f"stream/{name_of(root, 'stream', 's1')}", f"database/{name_of(root, 'database', 'plate4')}"]
    write_streams(root / "streams.csv", [(q1, frames, [2.0, 1.0])])  # q2: no row, no stream
    return root


def test_a_stream_frames_own_rows_widen_the_streams_exclusions(walked):
    exclusions = write_exclusions(walked, [("stream", "s1", "near4")])
    result = run(walked, exclusions, stream=True)
    q1, q2 = result["per_query"]
    assert q1["stream_excluded"] == sorted(name_of(walked, "database", n) for n in ("near4", "plate4"))
    assert "near4" in q1["rerank_top1"]  # the query's own protocol allows near4 ...
    assert "near4" not in q1["stream_top1"] and "plate4" not in q1["stream_top1"]  # ... its stream's does not
    assert q2["stream_excluded"] == [] and not q2["stream_frames"]
    assert q2["stream_top1"] == q2["rerank_top1"]  # no stream: answered as one frame


def test_one_frame_under_the_streams_exclusions_is_what_it_says(walked):
    exclusions = write_exclusions(walked, [("stream", "s1", "near4")])
    streamed = run(walked, exclusions, stream=True)
    # the same query with its stream's exclusions written out as its own, and no stream
    widened = write_exclusions(walked, [("queries", "q1", "near4"), ("queries", "q1", "plate4")])
    single = run(walked, widened)
    assert streamed["results"]["all"]["rerank_stream_exclusions"] == single["results"]["all"]["rerank"]
    assert single["per_query"][0]["rerank_top1"] == name_of(walked, "database", "twin5")  # no floor text is left
    assert streamed["results"]["floor 4"]["rerank_stream_exclusions"]["R@1"] == 50.0  # q1 wrong, q2 right


def test_a_streams_own_frame_never_teaches_the_floor(walked):
    # plate4's "405" is the map's only floor-4 text; it is a frame of q1's stream, so q1 may not learn it;
    # q2 (its own neighbour near4 excluded) may: the leave-out is per query, not a smaller map for all
    exclusions = write_exclusions(walked, [("stream", "s1", "near4"), ("queries", "q2", "near4")])
    q1, q2 = run(walked, exclusions, stream=True)["per_query"]
    assert q1["stream_top1"] == name_of(walked, "database", "twin5")  # far4 when "405" voted floor 4
    assert q2["vpr_top1"] == name_of(walked, "database", "twin5")
    assert q2["rerank_top1"] == q2["stream_top1"] == name_of(walked, "database", "far4")  # "401" -> 4## -> floor 4


def random_records(seed: int, count: int = 60) -> list[MapRecord]:
    """Images on four floors with room numbers, floor signs and texts seen everywhere."""
    rng = random.Random(seed)
    words = ["EXIT", "LIFT", "12345", "B2", "CAFE"]
    records = []
    for i in range(count):
        floor = rng.choice((1, 2, 3, 4))
        texts = [f"{floor}{rng.randrange(20):02d}" for _ in range(rng.randrange(3))]
        texts += rng.sample(words, rng.randrange(3)) + ([f"{rng.choice((1, 2, 3, 4))}F"] if rng.random() < 0.2 else [])
        pose = Pose(rng.uniform(0, 60), rng.uniform(0, 20), floor, 0.0)
        records.append(MapRecord(f"i{i}", "", pose, [TextBox(t, 0.99, QUAD) for t in texts]))
    return records


@pytest.mark.parametrize("filters", [("digits",), ("digits", "idf")])
@pytest.mark.parametrize("numbering", [False, True])
def test_leaving_images_out_equals_learning_without_them(filters, numbering):
    config = RerankConfig(filters=filters, idf_max_places=3, floor_numbering=numbering)
    for seed in range(20):
        records = random_records(seed)
        left_out = set(random.Random(seed).sample(range(len(records)), 15))
        kept = [i for i in range(len(records)) if i not in left_out]
        full = Reranker(config, records)
        subtracted = full.without(left_out)
        rebuilt = Reranker(config, [records[i] for i in kept])
        assert subtracted.floor_evidence.floor_of == rebuilt.floor_evidence.floor_of
        assert subtracted.floor_evidence.offsets == rebuilt.floor_evidence.offsets
        assert subtracted.floor_evidence.mixed == rebuilt.floor_evidence.mixed
        assert [subtracted.database_texts[i] for i in kept] == rebuilt.database_texts
        if "idf" in filters:
            assert subtracted.idf.dropped == rebuilt.idf.dropped
        probe = ["101", "2F", "EXIT", "312", "CAFE", "455", "1203"]
        assert subtracted.query_texts([TextBox(t, 0.99, QUAD) for t in probe]) == rebuilt.query_texts(
            [TextBox(t, 0.99, QUAD) for t in probe]
        )
        assert (
            full.without(()) is full
            and full.floor_evidence.floor_of == Reranker(config, records).floor_evidence.floor_of
        )


def test_the_confidence_auc_says_how_well_it_orders_right_before_wrong():
    right, wrong = [True, True, False, False], [0.9, 0.8, 0.3, 0.2]
    assert ranking_auc(wrong, right) == 1.0  # a threshold separates them
    assert ranking_auc(wrong[::-1], right) == 0.0  # the wrong answers are the surer
    assert ranking_auc([0.5, 0.5, 0.5, 0.5], right) == 0.5  # ties: says nothing
    assert ranking_auc([0.9, 0.2, 0.8, 0.3], right) == 0.5
    assert ranking_auc([0.9, 0.8], [True, True]) is None
    curve = precision_recall([0.9, 0.8, 0.3, 0.2], right, (0.5,))
    assert curve["auc"] == 1.0 and curve["at_95_precision"]["answered"] == 2
    with pytest.raises(ValueError, match="one per answer"):
        ranking_auc([0.9], right)
