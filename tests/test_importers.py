"""Importers of IE Tower and VPR-Bench into the evaluation layout, on fake folders and (when present) real data."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from textinplace.datasets.importers import (
    floor_from_label,
    import_ie_tower,
    import_vpr_bench,
    safe_token,
    video_and_frame,
)
from textinplace.datasets.layout import LayoutError, load_eval_dataset, parse_pose, read_streams
from textinplace.evaluation.recall import read_exclusion_pairs, read_exclusions

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
IE_TOWER = DATA / "ie-tower-dev"
CORRIDOR = DATA / "vpr-bench-corridor"
COLUMNS = ["image_path", "label", "split", "device", "lighting", "area", "section", "floor_range"]


def write_image(path: Path, value: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((8, 12, 3), value, dtype=np.uint8))


def fake_ie_tower(root: Path, videos: dict[tuple[str, str], int] | None = None) -> Path:
    """A dataset.csv with every 5th frame of a video (6, 11, ...) a query, and its JPEGs."""
    videos = videos or {
        ("floor3", "f03_hallway_main"): 12,
        ("floor3", "f03_stairs_main"): 4,
        ("basement2", "b2_lift"): 7,
    }
    rows = []
    for (label, video), frames in videos.items():
        for frame in range(1, frames + 1):
            path = f"processed_frames/{label}/{video}_frame_{frame:06d}.jpg"
            write_image(root / path, 10 * frame)
            split = "query" if frame % 5 == 1 and frame > 1 else "gallery"
            rows.append({"image_path": path, "label": label, "split": split, "area": "hallway"})
    with open(root / "dataset.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return root


def test_label_and_path_parsing() -> None:
    assert [floor_from_label(x) for x in ("floor3", "floor10", "basement2", "basement0")] == [3, 10, -2, 0]
    with pytest.raises(LayoutError, match="rooftop"):
        floor_from_label("rooftop")
    assert video_and_frame("processed_frames/floor3/f03_hallway_main_frame_000012.jpg") == (
        "floor3/f03_hallway_main",
        12,
    )
    with pytest.raises(LayoutError, match="_frame_"):
        video_and_frame("processed_frames/floor3/f03.jpg")
    assert safe_token("processed_frames/floor3/a b@c_frame_000001.jpg") == "floor3__a_b_c_frame_000001"


def test_fake_ie_tower(tmp_path: Path) -> None:
    src = fake_ie_tower(tmp_path / "src")
    out = tmp_path / "eval"
    counts = import_ie_tower(src, out, window=2)
    assert (counts["queries"], counts["database"], counts["videos"]) == (3, 20, 3)
    assert counts["floors"] == {
        -2: {"label": "basement2", "queries": 1, "database": 6},
        3: {"label": "floor3", "queries": 2, "database": 14},
    }
    dataset = load_eval_dataset(out)
    assert sorted(p.floor for p in dataset.query_poses) == [-2, 3, 3]
    assert all((p.x, p.y) == (0.0, 0.0) for p in dataset.query_poses + dataset.database_poses)
    assert all(p.is_symlink() and p.resolve().is_file() for p in dataset.database)
    query = out / "queries" / "@0.00@0.00@3@0.0@floor3__f03_hallway_main_frame_000006@.jpg"
    assert query.resolve() == (src / "processed_frames/floor3/f03_hallway_main_frame_000006.jpg").resolve()

    # +-2 frames of its own video: hallway 6 -> 4, 5, 7, 8; hallway 11 -> 9, 10, 12; lift 6 -> 4, 5, 7.
    rows = set(read_exclusion_pairs(out / "exclude_window2.csv"))
    query_names = {p.name for p in dataset.queries}
    pairs = {(q, db) for q, db in rows if q in query_names}
    assert counts["excluded_pairs"] == len(pairs) == 10
    hallway_11 = {db for q, db in pairs if "f03_hallway_main_frame_000011" in q}
    assert {parse_pose(db).floor for db in hallway_11} == {3}
    assert sorted(db.split("_frame_")[1][:6] for db in hallway_11) == ["000009", "000010", "000012"]
    database_names = {p.name for p in dataset.database}
    assert all(q in query_names and db in database_names for q, db in pairs)
    assert not any("stairs" in db for _, db in pairs)
    assert counts["queries_without_positive"] == 0

    # streams: the 4 frames before each query, of its own video; each stream frame's own +-2 window excluded
    streams = read_streams(out)
    hallway_11 = next(k for k in streams if "hallway_main_frame_000011" in k)
    assert [k.split("_frame_")[1][:6] for _, k in streams[hallway_11].frames] == [
        "000007",
        "000008",
        "000009",
        "000010",
    ]
    assert streams[hallway_11].seconds == (4.0, 3.0, 2.0, 1.0)
    assert all(side == "database" for s in streams.values() for side, _ in s.frames)
    frame_7 = next(k for _, k in streams[hallway_11].frames if "000007" in k)
    assert sorted(db.split("_frame_")[1][:6] for f, db in rows if f == frame_7) == [
        "000005",
        "000007",
        "000008",
        "000009",
    ]
    assert counts["stream_frames"] == sum(len(s.frames) for s in streams.values()) == 4 + 4 + 4

    # read per query (benchmarks/scale.py): the stream frames' rows are accepted as the database images they are
    query_list, database_list = sorted(query_names), sorted(database_names)
    with pytest.raises(LayoutError, match="does not name an image"):
        read_exclusions(out / "exclude_window2.csv", query_list, database_list)
    per_query = read_exclusions(out / "exclude_window2.csv", query_list, database_list, database_list)
    assert sum(map(len, per_query)) == counts["excluded_pairs"]


def test_whole_walk_streams_list_every_earlier_frame_of_the_video(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from textinplace.cli import app

    src = fake_ie_tower(tmp_path / "src")
    result = CliRunner().invoke(app, ["import", "ie-tower", str(src), str(tmp_path / "all"), "--stream-length", "all"])
    assert result.exit_code == 0, result.output
    streams = read_streams(tmp_path / "all")
    hallway_11 = next(k for k in streams if "hallway_main_frame_000011" in k)
    frames = [int(k.split("_frame_")[1][:6]) for _, k in streams[hallway_11].frames]
    assert frames == list(range(1, 11))  # the walk so far: frames 1-10 of its own video
    assert streams[hallway_11].seconds == tuple(float(11 - f) for f in frames)
    assert not any("stairs" in k for _, k in streams[hallway_11].frames)
    import_ie_tower(src, tmp_path / "none", stream_length=0)
    assert all(not s.frames for s in read_streams(tmp_path / "none").values())
    bad = CliRunner().invoke(app, ["import", "ie-tower", str(src), str(tmp_path / "bad"), "--stream-length", "many"])
    assert bad.exit_code != 0 and "give a number of frames or all" in bad.output
    with pytest.raises(ValueError, match="stream length must be >= 0"):
        import_ie_tower(src, tmp_path / "negative", stream_length=-1)
    assert not (tmp_path / "negative").exists()


def test_fake_ie_tower_copies_and_window_leaving_no_positive(tmp_path: Path) -> None:
    src = fake_ie_tower(tmp_path / "src", {("floor4", "f04_x"): 6, ("basement4", "b4_y"): 6})
    counts = import_ie_tower(src, tmp_path / "eval", window=5, link=False)
    assert counts["excluded_pairs"] == 10 and counts["queries_without_positive"] == 2
    assert not any(p.is_symlink() for p in (tmp_path / "eval" / "database").iterdir())
    assert (tmp_path / "eval" / "exclude_window5.csv").is_file()


def test_ie_tower_errors(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match="dataset.csv"):
        import_ie_tower(tmp_path, tmp_path / "eval")
    src = fake_ie_tower(tmp_path / "src")
    text = (src / "dataset.csv").read_text(encoding="utf-8")

    (src / "dataset.csv").write_text(text.replace("split", "subset", 1), encoding="utf-8")
    with pytest.raises(LayoutError, match="missing column.*split"):
        import_ie_tower(src, tmp_path / "eval")

    (src / "dataset.csv").write_text(text.replace("basement2,", "mezzanine,", 1), encoding="utf-8")
    with pytest.raises(LayoutError, match=r"line \d+: label 'mezzanine'"):
        import_ie_tower(src, tmp_path / "eval")

    (src / "dataset.csv").write_text(text, encoding="utf-8")
    (src / "processed_frames/floor3/f03_stairs_main_frame_000002.jpg").unlink()
    with pytest.raises(LayoutError, match="1 image file.*f03_stairs_main_frame_000002"):
        import_ie_tower(src, tmp_path / "eval")
    assert list(tmp_path.iterdir()) == [src]  # nothing written, no temporary folder left

    write_image(src / "processed_frames/floor3/f03_stairs_main_frame_000002.jpg", 0)
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "old.txt").write_text("x")
    with pytest.raises(LayoutError, match="not an empty folder"):
        import_ie_tower(src, tmp_path / "eval")


def test_ie_tower_two_labels_on_one_floor(tmp_path: Path) -> None:
    src = fake_ie_tower(tmp_path / "src", {("floor0", "f00_a"): 6, ("basement0", "b0_a"): 6})
    with pytest.raises(LayoutError, match="both map to floor 0"):
        import_ie_tower(src, tmp_path / "eval")


@pytest.mark.skipif(not IE_TOWER.is_dir(), reason=f"real data absent: {IE_TOWER}")
def test_real_ie_tower(tmp_path: Path) -> None:
    counts = import_ie_tower(IE_TOWER, tmp_path / "eval", window=5)
    assert (counts["queries"], counts["database"], counts["videos"]) == (212, 1019, 60)
    assert sorted(counts["floors"]) == [-4, -3, -2, 0, 3, 4, 5, 6, 7, 8, 9]
    assert counts["excluded_pairs"] > 0 and counts["queries_without_positive"] == 0
    dataset = load_eval_dataset(tmp_path / "eval")
    assert len(dataset.queries) == 212 and len(dataset.database) == 1019


def fake_corridor(root: Path, frames: int = 8, window: int = 2) -> Path:
    for side in ("query", "ref"):
        for i in range(frames):
            write_image(root / side / f"{i:07d}.jpg", 20 * i)
    truth = np.empty((frames, 2), dtype=object)
    for i in range(frames):
        truth[i, 0] = i
        truth[i, 1] = list(range(max(0, i - window), min(frames, i + window + 1)))
    np.save(root / "ground_truth_new.npy", truth, allow_pickle=True)
    return root


def test_fake_vpr_bench(tmp_path: Path) -> None:
    src = fake_corridor(tmp_path / "src")
    counts = import_vpr_bench(src, tmp_path / "eval")
    assert counts["spacing_m"] == 4.0 and (counts["queries"], counts["database"]) == (8, 8)
    assert counts["missing_pairs"] == counts["extra_pairs"] == 0 and counts["jaccard"] == 1.0
    assert counts["queries_matching_gt"] == 8
    dataset = load_eval_dataset(tmp_path / "eval")
    assert sorted(p.x for p in dataset.query_poses) == [4.0 * i for i in range(8)]
    assert {p.floor for p in dataset.database_poses} == {0}
    streams = read_streams(tmp_path / "eval")
    by_x = {parse_pose(q).x: s for q, s in streams.items()}
    assert [parse_pose(k).x for _, k in by_x[24.0].frames] == [8.0, 12.0, 16.0, 20.0]
    assert by_x[24.0].seconds == (4.0, 3.0, 2.0, 1.0) and by_x[0.0].frames == ()
    assert all(side == "queries" for s in streams.values() for side, _ in s.frames)

    narrower = import_vpr_bench(src, tmp_path / "eval1", positives_window=1)
    assert narrower["extra_pairs"] == 0 and narrower["missing_pairs"] == 2 * 6  # the pairs two frames apart


def test_vpr_bench_errors(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match="query"):
        import_vpr_bench(tmp_path, tmp_path / "eval")
    src = fake_corridor(tmp_path / "src")
    (src / "ground_truth_new.npy").unlink()
    with pytest.raises(LayoutError, match="ground_truth_new.npy"):
        import_vpr_bench(src, tmp_path / "eval")


@pytest.mark.skipif(not CORRIDOR.is_dir(), reason=f"real data absent: {CORRIDOR}")
def test_real_vpr_bench(tmp_path: Path) -> None:
    counts = import_vpr_bench(CORRIDOR, tmp_path / "eval")
    assert (counts["queries"], counts["database"]) == (111, 111)
    assert counts["gt_pairs"] == counts["layout_pairs"] == 549
    assert counts["missing_pairs"] == counts["extra_pairs"] == 0 and counts["queries_matching_gt"] == 111
