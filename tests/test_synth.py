"""The synthetic Maze-with-Text generator: layout, text ground truth, determinism, panorama cutting, walks."""

from __future__ import annotations

import csv
import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from textinplace.datasets.layout import list_images, load_eval_dataset, parse_pose, read_streams
from textinplace.synth import (
    GENERATOR_VERSION,
    Renderer,
    RenderUnavailable,
    build_floor,
    cut_panorama,
    generate,
    make_layout,
    resolve_config,
    with_trajectories,
)
from textinplace.synth.building import TextWord
from textinplace.synth.camera import Camera
from textinplace.synth.groundtruth import Box, visible_texts
from textinplace.synth.walks import plan_walks, walk_graph

TINY = resolve_config("tiny")
GT_LINE = re.compile(r"^(-?\d+,){8}\S+$")


def require_egl() -> None:
    try:
        Renderer((64, 48), samples=1).close()
    except RenderUnavailable as error:
        pytest.skip(f"rendering needs a headless OpenGL (EGL) context: {error}")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    require_egl()
    out = tmp_path_factory.mktemp("synth") / "tiny"
    return out, generate(out, "tiny", seed=0, progress=False)


def test_tiny_preset_writes_the_evaluation_layout(tiny_dataset: tuple[Path, dict]) -> None:
    out, counts = tiny_dataset
    dataset = load_eval_dataset(out)
    assert {p.floor for p in dataset.database_poses} == {1, 2}
    assert {p.floor for p in dataset.query_poses} == {1, 2}
    assert all(p.heading is not None and 0 <= p.heading < 360 for p in dataset.database_poses)
    assert len(dataset.database) == counts["total"]["database"] >= 16
    assert len(dataset.queries) == counts["total"]["queries"] > 0
    assert counts["total"]["queries"] <= counts["total"]["query_candidates"]
    with open(out / "counts.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["floor"]) for r in rows] == [1, 2]
    assert sum(int(r["database"]) for r in rows) == len(dataset.database)
    meta = json.loads((out / "meta.json").read_text())
    assert (meta["seed"], meta["preset"], meta["generator"]) == (0, "tiny", GENERATOR_VERSION)
    assert not list(out.parent.glob(".tiny.*")), "the temporary folder must be gone"


def test_same_seed_gives_the_same_bytes(tiny_dataset: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = tiny_dataset
    again = tmp_path / "again"
    generate(again, "tiny", seed=0, progress=False)
    first = [p.relative_to(out) for p in sorted(out.rglob("*")) if p.is_file()]
    second = [p.relative_to(again) for p in sorted(again.rglob("*")) if p.is_file()]
    assert first == second
    image = next(p for p in first if p.suffix == ".jpg")
    assert (out / image).read_bytes() == (again / image).read_bytes()
    assert (out / "meta.json").read_bytes() == (again / "meta.json").read_bytes()


def test_different_seeds_give_different_buildings() -> None:
    layouts = [make_layout(TINY, seed) for seed in range(4)]
    signatures = {(lay.shape, lay.corridor_width_m, tuple(lay.walls), lay.style) for lay in layouts}
    assert len(signatures) == 4
    again = make_layout(TINY, 3)
    assert (again.walls, again.fixtures, again.style) == (layouts[3].walls, layouts[3].fixtures, layouts[3].style)


def test_ground_truth_files_are_icdar_lines(tiny_dataset: tuple[Path, dict]) -> None:
    out, _ = tiny_dataset
    legible = 0
    for side in ("database", "queries"):
        images = list_images(out / side)
        gts = sorted((out / "gts" / side).glob("*.txt"))
        assert [g.stem for g in gts] == sorted(i.stem for i in images)
        for gt in gts:
            for line in gt.read_text().splitlines():
                assert GT_LINE.match(line), f"{gt.name}: {line!r}"
                coordinates = np.array(line.split(",")[:8], int).reshape(4, 2)
                assert (coordinates >= 0).all() and (coordinates[:, 0] < 640).all() and (coordinates[:, 1] < 480).all()
                legible += line.split(",", 8)[8] != "###"
    assert legible > 20


def test_floors_differ_in_door_plates_and_share_repeated_texts() -> None:
    layout = make_layout(TINY, 0)
    words = {floor: build_floor(layout, floor).words for floor in (1, 2, 4)}
    doors = {floor: {w.text for w in ws if w.source == "door" and w.text.isdigit()} for floor, ws in words.items()}
    assert doors[1] and doors[1].isdisjoint(doors[2])
    assert all(number.startswith("4") and len(number) == 3 for number in doors[4])
    assert {"401", "402"} <= doors[4]
    for floor_words in words.values():
        texts = {w.text for w in floor_words}
        assert {"EXIT", "Hydrant", "12345"} <= texts
    assert "4F" in {w.text for w in words[4]} and "4F" not in {w.text for w in words[1]}
    geometry = [build_floor(layout, floor).mesh["wall"] for floor in (1, 2)]
    assert np.array_equal(*geometry), "floors share their walls"


def test_door_numbers_in_ground_truth_carry_the_floor(tiny_dataset: tuple[Path, dict]) -> None:
    out, _ = tiny_dataset
    seen = 0
    for gt in (out / "gts" / "database").glob("*.txt"):
        floor = parse_pose(gt.with_suffix(".jpg").name).floor
        for line in gt.read_text().splitlines():
            text = line.split(",", 8)[8]
            if re.fullmatch(r"\d{3}", text):
                assert text.startswith(str(floor))
                seen += 1
    assert seen > 0


def test_has_text_selects_the_queries_and_failures_leave_nothing(tmp_path: Path) -> None:
    require_egl()
    one_floor = resolve_config("tiny", floors=1)
    counts = generate(tmp_path / "none", one_floor, seed=1, has_text=lambda image: False, progress=False)
    assert counts["total"]["queries"] == 0 and counts["total"]["database"] > 0
    assert list((tmp_path / "none" / "queries").iterdir()) == []
    with pytest.raises(FileExistsError):
        generate(tmp_path / "none", one_floor, seed=1, progress=False)

    def broken(image: np.ndarray) -> bool:
        raise RuntimeError("detector crashed")

    with pytest.raises(RuntimeError, match="detector crashed"):
        generate(tmp_path / "broken", one_floor, seed=1, has_text=broken, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["none"]


def test_ground_truth_projects_visible_words_only() -> None:
    camera = Camera((0.0, 0.0, 1.5), yaw_deg=0.0)
    word = TextWord("401", np.array([[3, 0.2, 1.6], [3, -0.2, 1.6], [3, -0.2, 1.4], [3, 0.2, 1.4]], float), "door")
    behind = TextWord("EXIT", word.corners * [-1, -1, 1], "exit")
    backwards = TextWord("402", word.corners[[1, 0, 3, 2]], "door")
    texts = visible_texts(camera, (word, behind, backwards), np.zeros((0, 2, 2)), [], TINY)
    assert [t.text for t in texts] == ["401"]
    np.testing.assert_allclose(texts[0].quad[0], [320 - 320 * 0.2 / 3, 240 - 320 * 0.1 / 3], atol=1e-6)
    assert texts[0].height_px == pytest.approx(320 * 0.2 / 3)
    wall = np.array([[[2.0, -1.0], [2.0, 1.0]]])
    assert visible_texts(camera, (word,), wall, [], TINY) == []
    person = Box((1.0, -0.3, 0.0), (1.4, 0.3, 1.8))
    assert visible_texts(camera, (word,), np.zeros((0, 2, 2)), [person], TINY) == []
    far = TextWord("401", word.corners * [8, 1, 1], "door")
    assert [t.text for t in visible_texts(camera, (far,), np.zeros((0, 2, 2)), [], TINY)] == ["###"]


def longitude_panorama(width: int = 1024) -> np.ndarray:
    """An equirectangular image whose red/green channels hold cos/sin of the column's longitude."""
    longitude = np.radians((np.arange(width) + 0.5) / width * 360 - 180)
    row = np.stack([127.5 + 127 * np.cos(longitude), 127.5 + 127 * np.sin(longitude), np.full(width, 60.0)], axis=1)
    return np.repeat(row[None], width // 2, axis=0).round().astype(np.uint8)


def test_panorama_views_look_at_their_heading() -> None:
    headings = (0.0, 90.0, 180.0, 270.0, 33.0)
    views = cut_panorama(longitude_panorama(), headings_deg=headings)
    assert len(views) == len(headings)
    for heading, view in zip(headings, views):
        assert view.shape == (480, 640, 3)
        r, g, _ = view[240, 320].astype(float)
        seen = np.degrees(np.arctan2(g - 127.5, r - 127.5)) % 360
        assert abs((seen - heading + 180) % 360 - 180) < 2.0
        r_left, g_left, _ = view[240, 0].astype(float)
        left = np.degrees(np.arctan2(g_left - 127.5, r_left - 127.5)) % 360
        assert abs((left - (heading - 45) + 180) % 360 - 180) < 2.0, "the left edge is 45 degrees to the left"


def test_panorama_rejects_images_that_are_not_equirectangular() -> None:
    with pytest.raises(ValueError, match="twice as wide"):
        cut_panorama(np.zeros((100, 100, 3), np.uint8))


def test_panorama_files_keep_the_pose_layout(tmp_path):
    from textinplace.datasets.layout import Pose, format_name, parse_pose
    from textinplace.synth.panorama import cut_panorama_files

    equirect = np.zeros((256, 512, 3), np.uint8)
    equirect[:, :, 0] = np.arange(512)[None, :] // 2
    posed = tmp_path / format_name(Pose(3.0, 4.0, 2, 90.0), "pano1")
    Image.fromarray(equirect).save(posed)
    plain = tmp_path / "frame7.png"
    Image.fromarray(equirect).save(plain)
    written = cut_panorama_files([posed, plain], tmp_path / "views", size=(64, 48))
    assert len(written) == 8
    poses = [parse_pose(p) for p in written[:4]]
    assert [p.heading for p in poses] == [90.0, 0.0, 270.0, 180.0]
    assert {(p.x, p.y, p.floor) for p in poses} == {(3, 4, 2)}
    assert [p.name for p in written[4:]] == [f"frame7_h{h:03d}.jpg" for h in (0, 90, 180, 270)]


# sha256 of the tiny preset's (seed 0) sorted file names, counts.csv and meta.json as the generator wrote
# them before the query run could be walked (commit de80c95): the default path must not move.
TINY_SEED0_DIGEST = "5a11a77a86595278323700dd84605b8e8961b0e28ad34426baf6b2e636e8fa24"
WALKED_TINY = with_trajectories("tiny", frames_per_walk=24, coverage=1.0, transition_share=0.5)


def test_default_output_is_what_it_was_before_walks(tiny_dataset: tuple[Path, dict]) -> None:
    out, _ = tiny_dataset
    digest = hashlib.sha256("\n".join(sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())).encode())
    for name in ("counts.csv", "meta.json"):
        digest.update((out / name).read_bytes())
    assert digest.hexdigest() == TINY_SEED0_DIGEST
    assert not (out / "stream").exists() and not (out / "streams.csv").exists()


@pytest.fixture(scope="module")
def walked_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    require_egl()
    out = tmp_path_factory.mktemp("synth") / "walked"
    return out, generate(out, WALKED_TINY, seed=0, progress=False)


def test_walked_queries_have_their_streams(walked_dataset: tuple[Path, dict]) -> None:
    out, counts = walked_dataset
    dataset = load_eval_dataset(out)
    streams = read_streams(out)  # checks that every frame exists
    assert sorted(streams) == sorted(p.name for p in dataset.queries) and len(streams) == counts["total"]["queries"] > 0
    assert len(dataset.database) == counts["total"]["database"] == 32, "the database side is unchanged"
    length = WALKED_TINY.trajectory.stream_length
    step = WALKED_TINY.trajectory.frame_spacing_m / WALKED_TINY.trajectory.walk_speed_mps
    for query, stream in streams.items():
        walk, index = re.search(r"_walk(\d+)_(\d+)@", query).groups()
        assert {side for side, _ in stream.frames} == {"stream"}
        assert [re.search(r"_walk(\d+)_(\d+)@", f).groups() for _, f in stream.frames] == [
            (walk, f"{int(index) - k:03d}") for k in range(length, 0, -1)
        ]
        assert stream.seconds[-1] == pytest.approx(step) and all(
            a > b > 0 for a, b in zip(stream.seconds, stream.seconds[1:])
        )
    stream_files = list_images(out / "stream")
    assert len(stream_files) == counts["total"]["stream"]
    assert sorted(g.stem for g in (out / "gts" / "stream").glob("*.txt")) == sorted(p.stem for p in stream_files)
    with open(out / "walks.csv") as handle:
        frames = list(csv.DictReader(handle))
    assert len(frames) == len(stream_files) + len(dataset.queries)
    assert all((out / f["file"]).is_file() for f in frames)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["trajectory"]["frames_per_walk"] == 24 and meta["walks"]["changing_floors"] == 1


def test_walk_streams_are_rewritten_to_any_length(walked_dataset: tuple[Path, dict], tmp_path: Path) -> None:
    from textinplace.synth.dataset import write_walk_streams

    out, _ = walked_dataset
    again = write_walk_streams(out, WALKED_TINY.trajectory.stream_length, tmp_path / "streams.csv")
    assert again.read_text() == (out / "streams.csv").read_text()  # what the render wrote
    whole = write_walk_streams(out, None, tmp_path / "whole.csv")
    (tmp_path / "whole").mkdir()
    for side in ("database", "queries", "stream"):
        (tmp_path / "whole" / side).symlink_to(out / side)
    whole.rename(tmp_path / "whole" / "streams.csv")
    for query, stream in read_streams(tmp_path / "whole").items():
        index = int(re.search(r"_walk\d+_(\d+)@", query)[1])
        assert len(stream.frames) == index  # every earlier frame of its walk, the earlier queries too
    with pytest.raises(FileNotFoundError, match="trajectories"):
        write_walk_streams(tmp_path, 4)


def test_walks_are_deterministic_for_a_seed(walked_dataset: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = walked_dataset
    again = tmp_path / "again"
    generate(again, WALKED_TINY, seed=0, progress=False)
    first = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert first == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for name in ("streams.csv", "walks.csv", "meta.json", *[str(p) for p in first if "stream/" in str(p)][:3]):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name
    other = [(f.x, f.y, f.floor) for walk in plan_walks(make_layout(WALKED_TINY, 0), WALKED_TINY, 1) for f in walk]
    assert other != [
        (f.x, f.y, f.floor) for walk in plan_walks(make_layout(WALKED_TINY, 0), WALKED_TINY, 0) for f in walk
    ]


def test_walks_follow_the_corridors_and_ride_between_floors() -> None:
    config = with_trajectories("demo")
    layout = make_layout(config, 0)
    trajectory = config.trajectory
    walks = plan_walks(layout, config, 0)
    graph = walk_graph(layout, trajectory.portal_distance_m)
    riding = [walk for walk in walks if len({f.floor for f in walk}) > 1]
    assert len(riding) == round(trajectory.transition_share * len(walks)) > 0
    for walk in walks:
        assert len(walk) == trajectory.frames_per_walk
        assert all(layout.walkable(f.x, f.y, config.wall_clearance_m - 1e-9) for f in walk)
        for a, b in zip(walk, walk[1:]):
            if a.floor == b.floor:
                assert np.hypot(b.x - a.x, b.y - a.y) < 2 * trajectory.frame_spacing_m
                assert b.seconds - a.seconds == pytest.approx(trajectory.frame_spacing_m / trajectory.walk_speed_mps)
        moving = [(a, b) for a, b in zip(walk, walk[1:]) if a.floor == b.floor]
        misses = [
            abs((np.degrees(np.arctan2(b.y - a.y, b.x - a.x)) - a.heading_deg + 180) % 360 - 180) for a, b in moving
        ]
        assert np.median(misses) < 15, "the camera looks where the walk goes"
    for walk in riding:
        change = next(k for k in range(1, len(walk)) if walk[k].floor != walk[k - 1].floor)
        assert trajectory.stream_length < change < len(walk) - trajectory.stream_length
        last, first = walk[change - 1], walk[change]
        ride_s = min(trajectory.lift_wait_s + trajectory.lift_s_per_floor, trajectory.stair_s_per_floor)
        assert first.seconds - last.seconds >= ride_s
        near = [
            min(np.hypot(f.x - p[0], f.y - p[1]) for p in graph.points[list(graph.portals.values())])
            for f in (last, first)
        ]
        assert max(near) < config.query_offset_m[1] + 3 * trajectory.lateral_drift_m, (
            "a ride starts and ends at a portal"
        )
        assert len({f.floor for f in walk[change:]}) == 1


def test_trajectory_knobs_are_checked() -> None:
    with pytest.raises(ValueError, match="frames_per_walk=8"):
        plan_walks(make_layout(TINY, 0), with_trajectories("tiny", frames_per_walk=8), 0)


def test_a_faster_camera_walks_the_same_metres_in_more_frames() -> None:
    from textinplace.demo import ensure_building
    from textinplace.synth.config import TrajectoryConfig

    walks = TrajectoryConfig().at_spacing(0.25)  # 0.75 m -> 0.25 m: three frames where there was one
    assert (walks.frames_per_walk, walks.query_every, walks.stream_length) == (120, 15, 12)
    config = with_trajectories("demo", frame_spacing_m=0.25, frames_per_walk=120)
    for walk in plan_walks(make_layout(config, 0), config, 0)[:3]:
        steps = [b.seconds - a.seconds for a, b in zip(walk, walk[1:]) if a.floor == b.floor]
        assert np.allclose(steps, 0.25)  # 4 frames a second at the same walking speed
    with pytest.raises(ValueError, match="positive"):
        TrajectoryConfig().at_spacing(0.0)
    with pytest.raises(ValueError, match="trajectories"):
        ensure_building(Path("unused"), "tiny", 0, frame_spacing_m=0.25)


def test_a_building_without_walks_is_not_taken_for_one(tmp_path: Path) -> None:
    from textinplace.demo import ensure_building

    (tmp_path / "meta.json").write_text("{}")
    assert ensure_building(tmp_path, "tiny", 0) == tmp_path
    with pytest.raises(ValueError, match="without walks"):
        ensure_building(tmp_path, "tiny", 0, trajectories=True)


def test_database_only_renders_the_same_database(tiny_dataset: tuple[Path, dict], tmp_path: Path) -> None:
    out, _ = tiny_dataset
    alone = tmp_path / "alone"
    counts = generate(alone, "tiny", seed=0, progress=False, queries=False)
    assert counts["total"]["queries"] == 0 and not (alone / "queries").exists()
    for image in sorted((out / "database").iterdir()):
        assert (alone / "database" / image.name).read_bytes() == image.read_bytes()
    assert json.loads((alone / "meta.json").read_text())["runs"] == ["database"]
    with pytest.raises(ValueError, match="queries=False"):
        generate(tmp_path / "walked", WALKED_TINY, seed=0, progress=False, queries=False)


def test_training_set_buildings_vary_by_index_and_resume(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from textinplace.synth import trainset

    first, seed = trainset.building_variation("demo", 0)
    assert trainset.building_variation("demo", 0) == (first, seed) and seed == trainset.SEED_BASE
    others = [trainset.building_variation("demo", i)[0] for i in range(1, 6)]
    assert len({c.shapes for c in [first, *others]}) > 1 and len({c.camera_height_m for c in others}) == 5
    assert first.query_spacing_m == resolve_config("demo").query_spacing_m  # the query run's settings stay

    rendered = []

    def fake_generate(folder: Path, config, seed: int, progress: bool, overwrite: bool, queries: bool) -> None:
        assert not queries
        rendered.append(folder.name)
        (folder / "database").mkdir(parents=True)
        (folder / "meta.json").write_text(json.dumps({"counts": {"total": {"database": seed}}}))

    monkeypatch.setattr(trainset, "generate", fake_generate)
    trainset.render_training_set(tmp_path, 2, "demo", progress=False)
    manifest = trainset.render_training_set(tmp_path, 3, "demo", progress=False)
    assert rendered == ["b0000", "b0001", "b0002"]  # the rerun skipped the finished buildings
    assert manifest["images"] == 3 * trainset.SEED_BASE + 3
    assert trainset.building_folders(tmp_path) == [tmp_path / f"b000{i}" for i in range(3)]
    assert json.loads((tmp_path / "trainset.json").read_text()) == json.loads(json.dumps(manifest))


def test_synth_train_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from textinplace.cli import app
    from textinplace.synth import trainset

    calls = []
    monkeypatch.setattr(
        trainset, "render_training_set", lambda *args: calls.append(args) or {"buildings": [{}, {}], "images": 7}
    )
    result = CliRunner().invoke(app, ["synth-train", str(tmp_path), "--buildings", "2", "--preset", "tiny"])
    assert result.exit_code == 0, result.output
    assert calls == [(tmp_path, 2, "tiny")] and "2 buildings, 7 images" in result.output
