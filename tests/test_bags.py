"""ROS bags in and out: ROS 1 and ROS 2 (db3, mcap) bags made here, their poses, bad bags, and a round trip
from a recorded walk to a map, a localised stream and an answers bag."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scenes import draw_place
from typer.testing import CliRunner

from textinplace.cli import app
from textinplace.datasets.layout import parse_pose
from textinplace.recordings.bags import FLOOR_TOPIC, POSE_TOPIC, read_bag, write_bag
from textinplace.recordings.conventions import heading_deg, pose_matrix
from textinplace.recordings.track import RecordingError

FLOOR_M = 3.5


def yaw_q(deg: float) -> list[float]:
    half = math.radians(deg) / 2
    return [0.0, 0.0, math.sin(half), math.cos(half)]


def walk(jitter: int, start: float = 100.0) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """A robot's run over two floors: three places 30 m apart on floor 1, a lift ride, the same three on
    floor 2 (z + 3.5 m), one frame a second, the robot (body pose) looking along +x."""
    frames = []
    for k, (floor, place) in enumerate((f, p) for f in (1, 2) for p in range(3)):
        pose = pose_matrix([30.0 * place, 0.0, 0.2 + FLOOR_M * (floor - 1)], yaw_q(0.0))
        frames.append((start + k, draw_place(place, floor, jitter), pose))
    return frames


@pytest.mark.parametrize("name, compressed", [("run.db3", False), ("run.mcap", True), ("folder", False)])
def test_ros2_bags_read_back_in_order_with_poses(tmp_path, name, compressed):
    frames = walk(0)
    bag = write_bag(tmp_path / name, frames, compressed=compressed)
    read = list(read_bag(bag, "/camera/image_raw", pose_topic="/odom"))
    assert [f.timestamp for f in read] == [t for t, _, _ in frames]
    assert [f.pose[:3, 3].tolist() for f in read] == [pose[:3, 3].tolist() for _, _, pose in frames]
    assert {round(heading_deg(f.pose)) for f in read} == {0}  # the body looks along +x: so does the camera
    error = np.abs(read[4].load().astype(int) - frames[4][1]).mean()
    assert error < 5 if compressed else error == 0  # rgb8 comes back exactly, JPEG nearly


def test_ros1_bag_and_encodings(tmp_path):
    frames = walk(0)[:3]
    for encoding in ("rgb8", "bgr8", "mono8"):
        bag = write_bag(tmp_path / f"{encoding}.bag", frames, encoding=encoding)
        image = next(iter(read_bag(bag, "/camera/image_raw", pose_topic="/odom"))).load()
        assert image.shape == (480, 640, 3) and image.dtype == np.uint8
        if encoding == "mono8":
            assert (image[..., 0] == image[..., 1]).all()
        else:
            assert (image == frames[0][1]).all()  # bgr8 is turned back into RGB


def test_interpolated_poses_and_frames_without_one(tmp_path):
    frames = walk(0)
    poses_only = [(t, image, pose if k != 2 else None) for k, (t, image, pose) in enumerate(frames)]
    bag = write_bag(tmp_path / "gap.mcap", poses_only)
    read = list(read_bag(bag, "/camera/image_raw", pose_topic="/odom", max_gap_s=1.5))
    assert read[2].pose[:3, 3] == pytest.approx([15.0, 0.0, 1.95])  # halfway between frames 1 and 3
    strict = list(read_bag(bag, "/camera/image_raw", pose_topic="/odom", max_gap_s=0.5))
    assert [f.pose is None for f in strict] == [False, False, True, False, False, False]


def ros2_bag(path: Path, messages: list[tuple[str, str, float, object]]) -> Path:
    """A ROS 2 bag of (topic, type, seconds, message), written with rosbags' own writer."""
    from rosbags.rosbag2 import Writer

    with Writer(path, version=9) as writer:
        connections = {}
        for topic, msgtype, t, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store())
            writer.write(connections[topic], int(round(t * 1e9)), store().serialize_cdr(message, msgtype))
    return path


def store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def header(t: float, frame_id: str):
    types = store().types
    stamp = types["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9)))
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def image_message(t: float, image: np.ndarray, encoding: str = "rgb8"):
    height, width = image.shape[:2]
    return store().types["sensor_msgs/msg/Image"](
        header=header(t, "cam"),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=image.nbytes // height,
        data=np.ascontiguousarray(image).view(np.uint8).reshape(-1),
    )


def test_tf_chain_with_a_camera_looking_left(tmp_path):
    types = store().types

    def stamped(t, parent, child, xyz, q):
        transform = types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
            rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        message = types["geometry_msgs/msg/TransformStamped"](
            header=header(t, parent), child_frame_id=child, transform=transform
        )
        return types["tf2_msgs/msg/TFMessage"](transforms=[message])

    # the optical frame of a camera looking along the body's +y (left): z_opt = y_body, x_opt = x_body
    optical_q = [-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]
    tf = "tf2_msgs/msg/TFMessage"
    messages = [("/tf_static", tf, 0.0, stamped(0.0, "base_link", "camera_optical_frame", (0.1, 0, 1.0), optical_q))]
    messages += [("/tf", tf, t, stamped(t, "map", "base_link", (t - 10.0, 0, 0), yaw_q(30.0))) for t in (10.0, 11.0)]
    messages.append(("/cam", "sensor_msgs/msg/Image", 10.5, image_message(10.5, draw_place(0, 1))))
    bag = ros2_bag(tmp_path / "tf", messages)
    (frame,) = read_bag(bag, "/cam", tf=("map", "camera_optical_frame"), max_gap_s=0.6)
    assert heading_deg(frame.pose) == pytest.approx(120.0)  # the body's 30 degrees plus the camera's 90
    assert frame.pose[2, 3] == pytest.approx(1.0) and frame.pose[:3, 1] == pytest.approx([0, 0, -1])
    with pytest.raises(RecordingError, match="no transform chain from map to lidar.*frames: base_link"):
        list(read_bag(bag, "/cam", tf=("map", "lidar")))


def test_bad_bags_say_what_is_wrong(tmp_path):
    frames = walk(0)[:2]
    bag = write_bag(tmp_path / "run.mcap", frames)
    with pytest.raises(
        RecordingError, match="no topic '/image'; its topics: /camera/image_raw \\(sensor_msgs/msg/Image, 2"
    ):
        list(read_bag(bag, "/image", pose_topic="/odom"))
    with pytest.raises(RecordingError, match="topic /odom is nav_msgs/msg/Odometry, expected images"):
        list(read_bag(bag, "/odom", pose_topic="/odom"))
    types = store().types
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    messages = [("/cam", "sensor_msgs/msg/Image", t, image_message(t, image)) for t, image, _ in frames]
    stamped = types["geometry_msgs/msg/PoseStamped"](header=header(500.0, "map"), pose=pose)
    messages.append(("/pose", "geometry_msgs/msg/PoseStamped", 500.0, stamped))
    late = ros2_bag(tmp_path / "late", messages)
    with pytest.raises(
        RecordingError,
        match="none of the 2 images on /cam has a pose within --max-gap 0.1 s.*/pose \\(1 poses, 500.000-500.000 s"
        "\\); all 2 skipped",
    ):
        list(read_bag(late, "/cam", pose_topic="/pose"))
    for name in ("run.db3", "run.bag", "run.mcap"):
        good = bag if name == "run.mcap" else write_bag(tmp_path / name, frames)
        broken = tmp_path / f"broken-{name}"
        broken.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
        with pytest.raises(RecordingError, match=f"broken-{name}: cannot read this bag"):
            list(read_bag(broken, "/camera/image_raw", pose_topic="/odom"))
    with pytest.raises(RecordingError, match="already exists"):
        write_bag(bag, frames)


def test_mono16_and_bayer_images(tmp_path):
    rgb = np.zeros((64, 64, 3), np.uint8)
    rgb[..., 0] = 200  # red
    rgb[..., 2] = 30
    grey = np.linspace(0, 255, 64 * 64).reshape(64, 64).astype(np.uint8)
    mono16 = grey.astype(np.uint16) * 257
    mosaic = np.zeros((64, 64), np.uint8)  # RGGB: red at even rows and columns, blue at odd ones, green between
    mosaic[0::2, 0::2], mosaic[1::2, 1::2] = rgb[0::2, 0::2, 0], rgb[1::2, 1::2, 2]
    messages = [
        ("/mono16", "sensor_msgs/msg/Image", 1.0, image_message(1.0, mono16, "mono16")),
        ("/bayer", "sensor_msgs/msg/Image", 1.0, image_message(1.0, mosaic, "bayer_rggb8")),
    ]
    bag = ros2_bag(tmp_path / "raw", messages)
    (wide,) = read_bag(bag, "/mono16")
    assert np.abs(wide.load()[..., 1].astype(int) - grey).max() <= 1
    (bayer,) = read_bag(bag, "/bayer")
    colour = bayer.load()[8:-8, 8:-8].reshape(-1, 3).mean(axis=0)
    assert colour == pytest.approx([200, 0, 30], abs=3)  # red stays red: the pattern is read the right way round


def test_unsupported_encoding_is_named(tmp_path):
    odd = image_message(1.0, np.zeros((2, 2), np.uint8), "weird9")
    ros2_bag(tmp_path / "odd", [("/cam", "sensor_msgs/msg/Image", 1.0, odd)])
    (frame,) = read_bag(tmp_path / "odd", "/cam")
    with pytest.raises(RecordingError, match="/cam at t=1.000 s: encoding 'weird9' not supported"):
        frame.load()


def test_import_rosbag_reports_the_lift_ride(tmp_path):
    bag = write_bag(tmp_path / "map.db3", walk(0))
    result = CliRunner().invoke(
        app,
        ["import", "rosbag", str(bag), str(tmp_path / "out"), "--image-topic", "/camera/image_raw"]
        + ["--pose-topic", "/odom", "--floor-height", str(FLOOR_M)],
    )
    assert result.exit_code == 0, result.output
    assert (
        "kept 6 of 6 frames (floor 0: 3, floor 1: 3)" in result.output and "floor 0 -> 1 at t=103.0 s" in result.output
    )
    poses = sorted((parse_pose(p).floor, parse_pose(p).x) for p in (tmp_path / "out" / "database").iterdir())
    assert poses == [(0, 0.0), (0, 30.0), (0, 60.0), (1, 0.0), (1, 30.0), (1, 60.0)]
    missing = CliRunner().invoke(
        app, ["import", "rosbag", str(bag), str(tmp_path / "o2"), "--image-topic", "/cam", "--pose-topic", "/odom"]
    )
    assert missing.exit_code == 2 and "its topics: /camera/image_raw" in missing.output
    assert not (tmp_path / "o2").exists()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A mapping bag imported and mapped, a query bag (another visit) beside it."""
    from textinplace.api import build_map
    from textinplace.config import ModelConfig
    from textinplace.recordings.runs import write_run
    from textinplace.recordings.selection import FloorRule, SelectionConfig

    root = tmp_path_factory.mktemp("recorded")
    mapping = write_bag(root / "mapping.db3", walk(0))  # the query bag is an MCAP folder
    every = SelectionConfig(every_m=0.0, every_deg=0.0, blur_threshold=0.0)
    rule = FloorRule(floor_height_m=FLOOR_M)
    write_run(read_bag(mapping, "/camera/image_raw", "/odom"), root / "mapped", "mapping", floors=rule)
    build_map(root / "mapped" / "database", root / "map", ModelConfig(backbone="effnet"), progress=False)
    query_bag = write_bag(root / "query", walk(6, start=2000.0))
    frames = read_bag(query_bag, "/camera/image_raw", "/odom")
    write_run(frames, root / "queried", "query", side="queries", selection=every, floors=rule, stream_length=100)
    return root


def test_round_trip_bag_to_map_to_answers_bag(recorded, tmp_path):
    from rosbags.highlevel import AnyReader

    from textinplace.config import Config, ModelConfig
    from textinplace.evaluation.run import evaluate

    answers = tmp_path / "answers.mcap"
    result = CliRunner().invoke(
        app,
        ["localize", str(recorded / "map"), str(recorded / "query"), "--stream", "--image-topic", "/camera/image_raw"]
        + ["--pose-topic", "/odom", "--floor-height", str(FLOOR_M), "--out", str(answers), "--json"],
    )
    assert result.exit_code == 0, result.output
    run = json.loads(result.stdout[result.stdout.index("{") :])
    assert run["answered"] == 6 and run["messages"] == 6
    # the same frames read from folders: the evaluation layout of both runs, each query's stream all frames before it
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "database").symlink_to(recorded / "mapped" / "database")
    (dataset / "queries").symlink_to(recorded / "queried" / "queries")
    (dataset / "streams.csv").symlink_to(recorded / "queried" / "streams.csv")
    folder = evaluate(dataset, Config(ModelConfig(backbone="effnet")), recall_values=(1,), progress=False, stream=True)
    assert abs(run["recall_at_1"] - folder["results"]["all"]["stream"]["R@1"]) <= 100.0 / 6 + 1e-9  # one query
    assert run["recall_at_1"] >= 50.0 and run["floor_accuracy"] >= 50.0  # not a run that failed everywhere
    with AnyReader([answers]) as reader:
        topics = {name: info.msgtype for name, info in reader.topics.items()}
        assert topics == {POSE_TOPIC: "geometry_msgs/msg/PoseWithCovarianceStamped", FLOOR_TOPIC: "std_msgs/msg/String"}
        poses = [
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages([c for c in reader.connections if c.topic == POSE_TOPIC])
        ]
        floors = [
            json.loads(reader.deserialize(raw, c.msgtype).data)
            for c, _, raw in reader.messages([c for c in reader.connections if c.topic == FLOOR_TOPIC])
        ]
    assert [p.header.stamp.sec for p in poses] == [2000 + k for k in range(6)]
    assert {p.header.frame_id for p in poses} == {"map"} and len(poses[0].pose.covariance) == 36
    assert [f["floor"] for f in floors] == [a["floor"] for a in run["answers"]]
    z = [p.pose.pose.position.z for p in poses]
    assert z == pytest.approx([FLOOR_M * a["floor"] for a in run["answers"]])
    again = CliRunner().invoke(
        app,
        [
            "localize",
            str(recorded / "map"),
            str(recorded / "query"),
            "--stream",
            "--image-topic",
            "/camera/image_raw",
            "--out",
            str(answers),
        ],
    )
    assert again.exit_code == 2 and "already exists" in again.output
    broken = tmp_path / "broken.mcap"
    broken.write_bytes((recorded / "query" / "bag.mcap").read_bytes()[:50_000])
    half = tmp_path / "half.mcap"
    failed = CliRunner().invoke(
        app,
        [
            "localize",
            str(recorded / "map"),
            str(broken),
            "--stream",
            "--image-topic",
            "/camera/image_raw",
            "--out",
            str(half),
        ],
    )
    assert failed.exit_code == 2 and "broken.mcap: cannot read this bag" in failed.output
    assert not half.exists() and not list(tmp_path.glob(".half*"))  # no answers bag half-written


def test_a_bag_localised_with_height_from_poses_gives_the_stream_its_odometry_z(recorded, monkeypatch):
    """--height-from-poses: each frame's odometry z reaches the stream (the ride: 3.5 m up after the third
    frame); the climb itself is tested in tests/test_stream.py."""
    from textinplace.api import Localizer
    from textinplace.evaluation.recording import localize_recording
    from textinplace.stream import Stream

    pushed, push = [], Stream.push

    def recording_push(self, frame, timestamp=None, name=None, top=10, exclude=(), height_m=None):
        pushed.append(height_m)
        return push(self, frame, timestamp, name, top, exclude, height_m)

    monkeypatch.setattr(Stream, "push", recording_push)
    frames = read_bag(recorded / "query", "/camera/image_raw", "/odom")
    result = localize_recording(Localizer(recorded / "map"), frames, floor_height_m=FLOOR_M, heights=True)
    assert pushed == pytest.approx([0.2, 0.2, 0.2, 3.7, 3.7, 3.7])
    assert [a["floor"] for a in result["answers"]] == [0, 0, 0, 1, 1, 1]
    without = localize_recording(Localizer(recorded / "map"), read_bag(recorded / "query", "/camera/image_raw"))
    assert pushed[6:] == [None] * 6 and without["answered"] == 6


def test_benchmark_smoke_runs_and_writes_its_figures(tmp_path):
    """benchmarks/recordings.py --smoke: drawn scenes through bags, import, map, stream and eval."""
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    env = os.environ | {
        "TEXTINPLACE_SMOKE": str(tmp_path),  # under --smoke, benchmarks/common.py works and writes here
        "TEXTINPLACE_RESULTS": str(tmp_path),
        "PYTHONPATH": str(repo),
        "TEXTINPLACE_THREADS": "1",
    }
    done = subprocess.run(
        [sys.executable, "benchmarks/recordings.py", "--smoke"],
        cwd=repo,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads((tmp_path / "recordings_smoke.json").read_text())
    assert result["queries"] == result["answers_written"] == 6
    assert 0 < result["import_s"] < result["build_map_s"]
    assert result["r1_difference_queries"] <= 1


def test_the_answers_bag_is_in_the_buildings_map_frame(recorded, tmp_path):
    import shutil

    from rosbags.highlevel import AnyReader

    from textinplace.mapstore import MapStore

    named = tmp_path / "map"
    shutil.copytree(recorded / "map", named)
    MapStore.open(named).set_building("tower")
    answers = tmp_path / "answers.mcap"
    result = CliRunner().invoke(
        app,
        ["localize", str(named), str(recorded / "query"), "--stream", "--image-topic", "/camera/image_raw"]
        + ["--out", str(answers)],
    )
    assert result.exit_code == 0, result.output
    with AnyReader([answers]) as reader:
        frames = {
            reader.deserialize(raw, c.msgtype).header.frame_id
            for c, _, raw in reader.messages([c for c in reader.connections if c.topic == POSE_TOPIC])
        }
    assert frames == {"tower/map"}  # as the service's pose block for this map
