"""Recordings in: pose conventions, trajectory files and phone captures, frame selection and floors."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from scenes import draw_place

from textinplace.datasets.layout import LayoutError, parse_pose, read_streams
from textinplace.recordings.conventions import (
    body_to_optical,
    heading_deg,
    invert_pose,
    opengl_to_opencv,
    pose_matrix,
    quaternion_matrix,
    slerp,
    world_to_z_up,
    wxyz_to_xyzw,
)
from textinplace.recordings.files import read_colmap, read_nerfstudio, read_record3d, read_stray, read_tum
from textinplace.recordings.runs import write_run
from textinplace.recordings.selection import FloorRule, SelectionConfig, Summary, read_floor_ranges, select_frames
from textinplace.recordings.track import Frame, PoseTrack, RecordingError


def yaw_q(deg: float) -> np.ndarray:
    """(x, y, z, w) of a turn about z."""
    half = math.radians(deg) / 2
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def camera_looking(deg: float, position=(0.0, 0.0, 0.0)) -> np.ndarray:
    """An upright OpenCV camera-to-world (z up world) looking along yaw ``deg``."""
    return body_to_optical(pose_matrix(position, yaw_q(deg)))


# --- conventions ---------------------------------------------------------------------------------------


def test_quaternion_orders_and_matrix():
    assert wxyz_to_xyzw(np.array([1.0, 0.1, 0.2, 0.3])).tolist() == [0.1, 0.2, 0.3, 1.0]
    turn = quaternion_matrix(yaw_q(90))
    assert turn @ np.array([1.0, 0.0, 0.0]) == pytest.approx([0.0, 1.0, 0.0])
    assert quaternion_matrix(np.array([0, 0, 2.0, 0])) == pytest.approx(np.diag([-1.0, -1.0, 1.0]))  # normalised
    with pytest.raises(ValueError, match="not a rotation"):
        quaternion_matrix(np.zeros(4))


def test_world_to_camera_inverts_to_camera_to_world():
    camera_to_world = pose_matrix([1.0, 2.0, 3.0], yaw_q(30))
    world_to_camera = invert_pose(camera_to_world)
    assert world_to_camera @ camera_to_world == pytest.approx(np.eye(4))
    assert world_to_camera[:3, 3] != pytest.approx([1.0, 2.0, 3.0])  # not the position itself
    assert invert_pose(world_to_camera)[:3, 3] == pytest.approx([1.0, 2.0, 3.0])


def test_body_and_opengl_cameras_become_opencv_cameras():
    looking_x = camera_looking(0.0)
    assert looking_x[:3, 2] == pytest.approx([1, 0, 0]) and looking_x[:3, 1] == pytest.approx([0, 0, -1])
    assert heading_deg(camera_looking(90.0)) == pytest.approx(90.0)
    gl = np.eye(4)
    gl[:3, :3] = np.column_stack([[0, -1, 0], [0, 0, 1], [-1, 0, 0]])  # OpenGL: y up, looking along -z = +x
    assert opengl_to_opencv(gl) == pytest.approx(looking_x)
    assert heading_deg(gl) == pytest.approx(180.0)  # read without the conversion it looks backwards


def test_arkit_world_y_up_becomes_z_up():
    start = opengl_to_opencv(np.eye(4))  # ARKit's first camera: looking along -z, y up
    turned = world_to_z_up(start, "y")
    assert turned[:3, 1] == pytest.approx([0, 0, -1])  # the camera's down is the world's down
    assert heading_deg(turned) == pytest.approx(90.0)
    raised = np.eye(4)
    raised[:3, 3] = [0.0, -2.0, 0.0]
    assert world_to_z_up(raised, "-y")[:3, 3] == pytest.approx([0, 0, 2.0])
    with pytest.raises(ValueError, match="choose one of"):
        world_to_z_up(np.eye(4), "x")


def test_heading_offset_and_slerp():
    assert heading_deg(camera_looking(350.0), offset_deg=20.0) == pytest.approx(10.0)
    assert slerp(yaw_q(0), yaw_q(90), 0.5) == pytest.approx(yaw_q(45))
    assert slerp(yaw_q(0), -yaw_q(90), 0.5) == pytest.approx(yaw_q(45))  # the short way round
    assert slerp(yaw_q(10), yaw_q(10.001), 0.5) == pytest.approx(yaw_q(10.0005), abs=1e-9)


def test_pose_track_interpolates_within_the_gap():
    track = PoseTrack([0.0, 1.0, 5.0], [[0, 0, 0], [2, 0, 0], [2, 0, 0]], [yaw_q(0), yaw_q(90), yaw_q(90)], "t")
    middle = track.at(0.5, 0.6)
    assert middle[:3, 3] == pytest.approx([1, 0, 0]) and middle[:3, :3] == pytest.approx(quaternion_matrix(yaw_q(45)))
    assert track.at(3.0, 0.6) is None  # 2 s from either pose
    assert track.at(5.3, 0.6)[:3, 3] == pytest.approx([2, 0, 0]) and track.at(5.7, 0.6) is None
    with pytest.raises(RecordingError, match="2 times, 1 positions"):
        PoseTrack([0, 1], [[0, 0, 0]], [yaw_q(0)] * 2, "t")


# --- selection and floors ------------------------------------------------------------------------------


def walk_frames(poses: list[tuple[float, np.ndarray | None]], images: list[np.ndarray] | None = None) -> list[Frame]:
    images = images or [draw_place(i % 3, 1) for i in range(len(poses))]
    return [
        Frame(t, f"f{i}", pose, lambda image=image: image) for i, ((t, pose), image) in enumerate(zip(poses, images))
    ]


def test_keyframes_by_distance_and_turn_drop_blur_and_count():
    poses = [(0.25 * i, camera_looking(0.0, (0.25 * i, 0.0, 0.0))) for i in range(9)]  # 2 m in 0.25 m steps
    poses += [(3.0, camera_looking(30.0, (2.0, 0.0, 0.0))), (4.0, None)]  # a turn on the spot; no pose
    images = [draw_place(i % 3, 1) for i in range(len(poses))]
    images[4] = cv2.GaussianBlur(images[4], (0, 0), 8)  # the second keyframe candidate is blurred
    summary = Summary()
    kept = list(select_frames(walk_frames(poses, images), SelectionConfig(every_m=1.0), FloorRule(floor=3), summary))
    assert [frame.name for frame, _, _ in kept] == ["f0", "f5", "f9"]  # f4 blurred, f5 the next candidate
    assert [pose.heading for _, pose, _ in kept] == [0.0, 0.0, 30.0] and {p.floor for _, p, _ in kept} == {3}
    assert summary.to_dict()["dropped"] == {
        "without_pose": 1,
        "without_floor": 0,
        "near_last_keyframe": 6,
        "blurred": 1,
    }
    assert "kept 3 of 11 frames (floor 3: 3)" in summary.line()
    everything = Summary()
    list(select_frames(walk_frames(poses), SelectionConfig(every_m=0, every_deg=0), FloorRule(), everything))
    assert everything.kept == 10 and everything.floors == {0: 10}


def test_a_z_jump_changes_the_floor_and_is_reported(tmp_path):
    poses = [(float(t), camera_looking(0.0, (0.0, 0.0, 0.1 + (3.6 if t >= 3 else 0.0)))) for t in range(6)]
    summary = Summary()
    rule = FloorRule(floor_height_m=3.5)
    kept = list(select_frames(walk_frames(poses), SelectionConfig(), rule, summary))
    assert [pose.floor for _, pose, _ in kept] == [0, 1]  # the same spot, kept again on the new floor
    assert summary.floor_changes == [{"t": 3.0, "from": 0, "to": 1, "z_from": 0.1, "z_to": pytest.approx(3.7)}]
    assert "floor 0 -> 1 at t=3.0 s (z 0.10 -> 3.70 m)" in summary.line()
    zero = FloorRule(floor_height_m=3.5, floor_zero_m=-3.4)  # floor 0 is a floor below where the run starts
    assert [p.floor for _, p, _ in select_frames(walk_frames(poses), SelectionConfig(), zero, Summary())] == [1, 2]
    table = tmp_path / "floors.csv"
    table.write_text("start,end,floor\n0,2.5,4\n2.5,4,5\n")
    ranges = Summary()
    kept = list(
        select_frames(walk_frames(poses), SelectionConfig(), FloorRule(ranges=read_floor_ranges(table)), ranges)
    )
    assert [pose.floor for _, pose, _ in kept] == [4, 5] and ranges.without_floor == 1  # t=5 is in no range
    table.write_text("start,end,floor\n3,2,1\n")
    with pytest.raises(RecordingError, match="floors.csv:2: end 2.0 is before start 3.0"):
        read_floor_ranges(table)
    with pytest.raises(ValueError, match="not several"):
        FloorRule(floor=1, floor_height_m=3.0)


def test_write_run_is_all_or_nothing(tmp_path):
    poses = [(float(t), camera_looking(90.0, (2.0 * t, 1.0, 0.0))) for t in range(4)]
    report = write_run(walk_frames(poses), tmp_path / "run", "test", side="queries", floors=FloorRule(floor=2))
    dataset = sorted((tmp_path / "run" / "queries").iterdir())
    assert [(parse_pose(p).x, parse_pose(p).floor, parse_pose(p).heading) for p in dataset] == [
        (0.0, 2, 90.0),
        (2.0, 2, 90.0),
        (4.0, 2, 90.0),
        (6.0, 2, 90.0),
    ]
    streams = read_streams(tmp_path / "run")
    assert streams[dataset[3].name].seconds == (3.0, 2.0, 1.0)
    paused = [(t + (10.0 if t >= 2 else 0.0), pose) for t, pose in poses]  # a 11 s pause before the third frame
    write_run(walk_frames(paused), tmp_path / "paused", "test", side="queries", stream_gap_s=5.0)
    paused_streams = read_streams(tmp_path / "paused")
    assert [len(paused_streams[n].frames) for n in sorted(paused_streams)] == [0, 1, 0, 1]
    assert report["selection"]["kept"] == 4 and json.loads((tmp_path / "run" / "import.json").read_text()) == report

    def failing():
        yield from walk_frames(poses)[:2]
        raise RecordingError("truncated")

    with pytest.raises(RecordingError, match="truncated"):
        write_run(failing(), tmp_path / "half", "test")
    assert not (tmp_path / "half").exists() and not list(tmp_path.glob(".half*"))
    with pytest.raises(RecordingError, match="no frame kept: kept 0 of 4 frames.*4 without a pose"):
        write_run(walk_frames([(t, None) for t, _ in poses]), tmp_path / "none", "test")
    with pytest.raises(LayoutError, match="already exists"):
        write_run(walk_frames(poses), tmp_path / "run", "test")


# --- trajectory files and captures ---------------------------------------------------------------------


def save(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path, quality=95)
    return path


def write_video(path: Path, frames: list[np.ndarray], fps: float, fourcc: str = "MJPG") -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, frames[0].shape[1::-1])
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def test_tum_trajectory_with_images_and_with_a_video(tmp_path):
    # the camera (OpenCV axes) walks +y while looking along +y: heading 90
    rotation = camera_looking(90.0)[:3, :3]
    q = np.array([-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])  # that rotation as (x, y, z, w)
    assert quaternion_matrix(q) == pytest.approx(rotation)
    lines = ["# timestamp tx ty tz qx qy qz qw"] + [f"{100 + t} 0 {t} 0 {' '.join(map(str, q))}" for t in range(3)]
    (tmp_path / "traj.txt").write_text("\n".join(lines) + "\n")
    for stamp in ("100.5", "101.0", "107.0"):
        save(tmp_path / "rgb" / f"{stamp}.png", draw_place(0, 1))
    frames = list(read_tum(tmp_path / "traj.txt", tmp_path / "rgb", max_gap_s=0.6))
    assert [f.timestamp for f in frames] == [100.5, 101.0, 107.0]
    assert frames[0].pose[:3, 3] == pytest.approx([0, 0.5, 0]) and heading_deg(frames[0].pose) == pytest.approx(90)
    assert frames[2].pose is None and frames[1].load().shape == (480, 640, 3)
    video = write_video(tmp_path / "walk.avi", [draw_place(i, 1) for i in range(3)], fps=2.0)
    from_video = list(read_tum(tmp_path / "traj.txt", video, max_gap_s=0.6))
    assert [f.timestamp for f in from_video] == pytest.approx([100.0, 100.5, 101.0])
    assert from_video[2].pose[:3, 3] == pytest.approx([0, 1.0, 0])
    (tmp_path / "rgb" / "cover.png").write_bytes(b"")
    with pytest.raises(RecordingError, match="cover.png: a TUM image is named by its timestamp"):
        list(read_tum(tmp_path / "traj.txt", tmp_path / "rgb"))
    (tmp_path / "bad.txt").write_text("100 0 0\n")
    with pytest.raises(RecordingError, match="bad.txt:1: expected 8 numbers"):
        list(read_tum(tmp_path / "bad.txt", video))


def test_colmap_images_txt_is_world_to_camera_wxyz(tmp_path):
    # COLMAP's usual world: y down (up is -y); camera 1 at (0, 0, 4) in that world looking along +x
    camera_to_world = np.eye(4)
    camera_to_world[:3, :3] = np.column_stack([[0, 0, -1], [0, 1, 0], [1, 0, 0]])  # x_cam, y_cam (down), z_cam
    camera_to_world[:3, 3] = [0.0, -1.5, 4.0]
    world_to_camera = invert_pose(camera_to_world)
    # (w, x, y, z) of world_to_camera's rotation
    r = world_to_camera[:3, :3]
    w = math.sqrt(1 + np.trace(r)) / 2
    wxyz = [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]
    t = world_to_camera[:3, 3]
    text = "# Image list\n" + f"2 {' '.join(map(str, wxyz))} {' '.join(map(str, t))} 1 b.jpg\n\n"
    text += "1 1 0 0 0 0 0 0 1 a.jpg\n10.0 20.0 -1\n"
    (tmp_path / "images.txt").write_text(text)
    for name in ("a.jpg", "b.jpg"):
        save(tmp_path / "images" / name, draw_place(0, 1))
    frames = list(read_colmap(tmp_path / "images.txt", tmp_path / "images", scale=2.0))
    assert [f.name for f in frames] == ["a", "b"] and [f.timestamp for f in frames] == [0.0, 1.0]
    b = frames[1].pose
    assert b[:3, 3] == pytest.approx([0.0, 8.0, 3.0])  # (x, z, -y) * 2: z-up metres
    assert b[:3, 1] == pytest.approx([0, 0, -1])  # upright
    assert heading_deg(b) == pytest.approx(0.0)
    (tmp_path / "images" / "a.jpg").unlink()
    with pytest.raises(RecordingError, match="1 image\\(s\\) of images.txt missing, e.g. a.jpg"):
        list(read_colmap(tmp_path / "images.txt", tmp_path / "images"))


def test_nerfstudio_transforms_are_opengl_camera_to_world(tmp_path):
    gl = np.eye(4)
    gl[:3, :3] = np.column_stack([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # OpenGL camera looking along +y, z up
    gl[:3, 3] = [1.0, 2.0, 0.5]
    frames = [{"file_path": "images/frame_00001.png", "transform_matrix": gl.tolist()}]
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 500, "frames": frames}))
    save(tmp_path / "images" / "frame_00001.png", draw_place(0, 1))
    (frame,) = read_nerfstudio(tmp_path / "transforms.json")
    assert heading_deg(frame.pose) == pytest.approx(90.0) and frame.pose[:3, 3] == pytest.approx([1, 2, 0.5])
    frames[0]["transform_matrix"] = gl[:3].tolist()
    (tmp_path / "transforms.json").write_text(json.dumps({"frames": frames}))
    with pytest.raises(RecordingError, match="frame images/frame_00001.png: transform_matrix must be 4x4"):
        list(read_nerfstudio(tmp_path / "transforms.json"))


def arkit_row(deg: float) -> list[float]:
    """An ARKit camera (y-up world, OpenGL axes) turned ``deg`` about the world's up (y): (qx, qy, qz, qw)."""
    half = math.radians(deg) / 2
    return [0.0, math.sin(half), 0.0, math.cos(half)]


def test_stray_scanner_and_record3d_use_arkit_poses(tmp_path):
    # ARKit: a camera turned +90 deg about y looks along -x; in z-up (x, -z, y) that is heading 180
    stray = tmp_path / "stray"
    stray.mkdir()
    write_video(stray / "rgb.mp4", [draw_place(i, 1) for i in range(3)], fps=10.0, fourcc="mp4v")
    with (stray / "odometry.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["timestamp", " frame", " x", " y", " z", " qx", " qy", " qz", " qw"])
        for i in (0, 2):  # frame 1 has no row
            writer.writerow([5.0 + i / 10, i, 0.0, 1.0, -float(i), *arkit_row(90.0)])
    frames = list(read_stray(stray))
    assert len(frames) == 3 and frames[1].pose is None
    assert frames[2].timestamp == pytest.approx(5.2) and frames[2].pose[:3, 3] == pytest.approx([0.0, 2.0, 1.0])
    assert heading_deg(frames[2].pose) == pytest.approx(180.0)
    record3d = tmp_path / "r3d"
    poses = [arkit_row(0.0) + [0.0, 0.0, 0.0], arkit_row(90.0) + [3.0, 1.5, 0.0]]
    (record3d / "metadata.json").parent.mkdir()
    (record3d / "metadata.json").write_text(json.dumps({"fps": 2, "poses": poses}))
    save(record3d / "rgbd" / "0.jpg", draw_place(0, 1))
    with pytest.raises(RecordingError, match="1 of 2 images missing, e.g. 1.jpg"):
        list(read_record3d(record3d))
    save(record3d / "rgbd" / "1.jpg", draw_place(1, 1))
    frames = list(read_record3d(record3d))
    assert [f.timestamp for f in frames] == [0.0, 0.5]
    assert [round(heading_deg(f.pose)) for f in frames] == [90, 180]
    assert frames[1].pose[:3, 3] == pytest.approx([3.0, 0.0, 1.5])


def test_a_capture_imports_into_the_layout(tmp_path):
    lines = [f"{t} {t} 0 0 -0.7071068 0 0 0.7071068" for t in range(4)]  # +1 m along x per second, looking along +y
    (tmp_path / "traj.txt").write_text("\n".join(lines))
    for t in range(4):
        save(tmp_path / "rgb" / f"{t}.0.png", draw_place(t % 3, 1))
    report = write_run(
        read_tum(tmp_path / "traj.txt", tmp_path / "rgb"), tmp_path / "map", "tum", floors=FloorRule(floor=1)
    )
    assert report["selection"]["kept"] == 4
    poses = [parse_pose(p) for p in sorted((tmp_path / "map" / "database").iterdir())]
    assert [(p.x, p.floor, p.heading) for p in poses] == [(float(t), 1, 90.0) for t in range(4)]
    from typer.testing import CliRunner

    from textinplace.cli import app

    args = ["import", "tum", str(tmp_path / "traj.txt"), str(tmp_path / "rgb"), str(tmp_path / "cli")]
    result = CliRunner().invoke(app, args + ["--every-m", "1.5", "--floor", "4", "--camera-yaw", "-90"])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())  # the console wraps long lines at its width
    assert "kept 2 of 4 frames (floor 4: 2); dropped 0 without a pose, 0 outside the floors table, 2 near" in said
    poses = [parse_pose(p) for p in sorted((tmp_path / "cli" / "database").iterdir())]
    assert [(p.x, p.floor, p.heading) for p in poses] == [(0.0, 4, 0.0), (2.0, 4, 0.0)]
    bad = CliRunner().invoke(app, args[:-1] + [str(tmp_path / "cli2"), "--floor", "1", "--floor-height", "3"])
    assert bad.exit_code == 2 and "not several" in bad.output
