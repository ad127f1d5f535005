"""Readers of trajectory files and phone captures: each yields :class:`~textinplace.recordings.track.Frame`
in time order, poses in the package's convention (:mod:`~textinplace.recordings.conventions`).

- :func:`read_tum`: a TUM trajectory (``timestamp tx ty tz qx qy qz qw``, camera-to-world) and a folder of
  images named by their timestamp (TUM RGB-D's ``rgb/1305031102.175304.png``) or a video.
- :func:`read_colmap`: COLMAP ``images.txt`` (world-to-camera, wxyz) and its image folder.
- :func:`read_nerfstudio`: nerfstudio ``transforms.json`` (camera-to-world, OpenGL camera axes).
- :func:`read_stray`: a Stray Scanner export (``rgb.mp4`` + ``odometry.csv``, ARKit poses).
- :func:`read_record3d`: a Record3D export (``metadata.json`` poses + ``rgbd/N.jpg``, ARKit poses).

COLMAP and nerfstudio know no time: their frames are taken ``step_s`` apart in name order. Their world
has no known up axis or unit: ``up`` and ``scale`` (metres per unit) say them.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from textinplace.datasets.layout import IMAGE_SUFFIXES
from textinplace.images import VIDEO_SUFFIXES, load_image, video_frames
from textinplace.recordings.conventions import (
    invert_pose,
    opengl_to_opencv,
    pose_matrix,
    world_to_z_up,
    wxyz_to_xyzw,
)
from textinplace.recordings.track import Frame, PoseTrack, RecordingError

STRAY_COLUMNS = ("timestamp", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")


def _placed(camera_to_world: np.ndarray, up: str, scale: float) -> np.ndarray:
    pose = world_to_z_up(camera_to_world, up)
    pose[:3, 3] *= scale
    return pose


def _image_file(path: Path):
    return lambda: load_image(path)


def _numbers(path: Path, line: int, fields: list[str], count: int) -> np.ndarray:
    try:
        values = np.array([float(v) for v in fields[:count]])
    except ValueError:
        values = np.array([])
    if len(values) != count:
        raise RecordingError(f"{path}:{line}: expected {count} numbers, got {' '.join(fields)!r}")
    return values


def read_tum_trajectory(path: str | Path) -> PoseTrack:
    """A TUM trajectory file: one ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments.

    Raises:
        RecordingError: a missing file, a line without 8 numbers, no pose.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such trajectory file")
    rows = []
    for line, text in enumerate(path.read_text().splitlines(), start=1):
        fields = text.replace(",", " ").split()
        if fields and not fields[0].startswith("#"):
            rows.append(_numbers(path, line, fields, 8))
    if not rows:
        raise RecordingError(f"{path}: no poses (lines 'timestamp tx ty tz qx qy qz qw')")
    table = np.stack(rows)
    return PoseTrack(table[:, 0], table[:, 1:4], table[:, 4:8], str(path))


def _decoded(image: np.ndarray):
    return lambda: image


def read_tum(
    trajectory: str | Path,
    images: str | Path,
    max_gap_s: float = 0.1,
    video_start_s: float | None = None,
    up: str = "z",
) -> Iterator[Frame]:
    """Frames of a TUM trajectory with a folder of images named ``<timestamp>.<ext>`` or a video, each
    with the trajectory's pose interpolated to its time (None beyond ``max_gap_s``).

    Args:
        video_start_s: a video's first frame in the trajectory's clock (default: the trajectory's first time).

    Raises:
        RecordingError: an image whose name is not a timestamp, neither a folder nor a video.
    """
    track, images = read_tum_trajectory(trajectory), Path(images)

    def posed(t: float) -> np.ndarray | None:
        pose = track.at(t, max_gap_s)
        return None if pose is None else world_to_z_up(pose, up)

    if images.is_dir():
        stamped = []
        for path in sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            try:
                stamped.append((float(path.stem), path))
            except ValueError:
                raise RecordingError(
                    f"{path}: a TUM image is named by its timestamp, e.g. 1305031102.175304.png"
                ) from None
        if not stamped:
            raise RecordingError(f"{images}: no images (looked for {', '.join(IMAGE_SUFFIXES)})")
        for t, path in sorted(stamped):
            yield Frame(t, path.stem.replace(".", "_"), posed(t), _image_file(path))
        return
    if images.suffix.lower() not in VIDEO_SUFFIXES or not images.is_file():
        raise RecordingError(f"{images}: expected a folder of images or a video ({', '.join(VIDEO_SUFFIXES)})")
    start = track.times[0] if video_start_s is None else video_start_s
    for t, index, image in video_frames(images, start):
        yield Frame(t, f"{images.stem}_{index:06d}", posed(t), _decoded(image))


def read_colmap(
    images_txt: str | Path, image_dir: str | Path, step_s: float = 1.0, up: str = "-y", scale: float = 1.0
) -> Iterator[Frame]:
    """Frames of a COLMAP model's ``images.txt`` (``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then a
    line of 2-D points, world-to-camera) in name order, ``step_s`` apart, images from ``image_dir/NAME``.

    Raises:
        RecordingError: a missing file, a line without the 7 pose numbers or a name, an image not found.
    """
    path, image_dir = Path(images_txt), Path(image_dir)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file (a COLMAP text model's images.txt)")
    lines = [(n, t) for n, t in enumerate(path.read_text().splitlines(), start=1) if not t.startswith("#")]
    entries = []
    for line, text in lines[::2]:  # each image's line is followed by its 2-D points' line
        fields = text.split()
        if len(fields) < 10:
            raise RecordingError(f"{path}:{line}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        numbers = _numbers(path, line, fields[1:8], 7)
        world_to_camera = pose_matrix(numbers[4:7], wxyz_to_xyzw(numbers[:4]))
        entries.append((" ".join(fields[9:]), invert_pose(world_to_camera)))
    if not entries:
        raise RecordingError(f"{path}: no images")
    missing = [name for name, _ in entries if not (image_dir / name).is_file()]
    if missing:
        raise RecordingError(f"{image_dir}: {len(missing)} image(s) of {path.name} missing, e.g. {missing[0]}")
    for i, (name, pose) in enumerate(sorted(entries, key=lambda e: e[0])):
        yield Frame(i * step_s, Path(name).stem, _placed(pose, up, scale), _image_file(image_dir / name))


def read_nerfstudio(
    transforms_json: str | Path, step_s: float = 1.0, up: str = "z", scale: float = 1.0
) -> Iterator[Frame]:
    """Frames of a nerfstudio ``transforms.json`` (``frames[]`` of ``file_path`` relative to the file and a
    4x4 camera-to-world ``transform_matrix`` with OpenGL camera axes), in ``file_path`` order, ``step_s`` apart.

    Raises:
        RecordingError: a missing or malformed file (the frame is named), an image not found.
    """
    path = Path(transforms_json)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file (nerfstudio's transforms.json)")
    try:
        frames = json.loads(path.read_text())["frames"]
        entries = [(f["file_path"], np.asarray(f["transform_matrix"], dtype=np.float64)) for f in frames]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise RecordingError(f"{path}: expected frames[] with file_path and transform_matrix ({error})") from None
    for name, matrix in entries:
        if matrix.shape != (4, 4):
            raise RecordingError(f"{path}: frame {name}: transform_matrix must be 4x4, got shape {matrix.shape}")
        if not (path.parent / name).is_file():
            raise RecordingError(f"{path}: frame {name}: no such image under {path.parent}")
    for i, (name, matrix) in enumerate(sorted(entries, key=lambda e: e[0])):
        pose = _placed(opengl_to_opencv(matrix), up, scale)
        yield Frame(i * step_s, Path(name).stem, pose, _image_file(path.parent / name))


def read_stray(folder: str | Path) -> Iterator[Frame]:
    """A Stray Scanner export: ``rgb.mp4`` and ``odometry.csv`` (``timestamp, frame, x, y, z, qx, qy, qz,
    qw``: ARKit camera-to-world per video frame). A video frame without a row has no pose.

    Raises:
        RecordingError: a missing file or column, a row that is not numbers.
    """
    folder = Path(folder)
    odometry, video = folder / "odometry.csv", folder / "rgb.mp4"
    for needed in (odometry, video):
        if not needed.is_file():
            raise RecordingError(f"{needed}: missing; a Stray Scanner export holds rgb.mp4 and odometry.csv")
    poses: dict[int, tuple[float, np.ndarray]] = {}
    with odometry.open(newline="") as handle:
        reader = csv.reader(handle, skipinitialspace=True)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in STRAY_COLUMNS if c not in header]
        if missing:
            raise RecordingError(f"{odometry}: columns {missing} are missing; found {header}")
        columns = [header.index(c) for c in STRAY_COLUMNS]
        for line, row in enumerate(reader, start=2):
            values = _numbers(odometry, line, [row[c] for c in columns if c < len(row)], len(columns))
            pose = pose_matrix(values[2:5], values[5:9])
            poses[int(values[1])] = (values[0], world_to_z_up(opengl_to_opencv(pose), "y"))
    if not poses:
        raise RecordingError(f"{odometry}: no rows")
    start = min(t for t, _ in poses.values())
    for t, index, image in video_frames(video, start):
        stamp, pose = poses.get(index, (t, None))
        yield Frame(stamp, f"{index:06d}", pose, _decoded(image))


def read_record3d(folder: str | Path) -> Iterator[Frame]:
    """A Record3D export: ``metadata.json`` (``poses``: one ``[qx, qy, qz, qw, tx, ty, tz]`` ARKit
    camera-to-world per frame, ``fps``) and ``rgbd/<index>.jpg``; frame i is at ``i / fps`` s.

    Raises:
        RecordingError: a missing file or field, poses that are not 7 numbers, fewer images than poses.
    """
    folder = Path(folder)
    metadata = folder / "metadata.json"
    if not metadata.is_file():
        raise RecordingError(f"{metadata}: missing; a Record3D export holds metadata.json and rgbd/")
    try:
        content = json.loads(metadata.read_text())
        poses, fps = np.asarray(content["poses"], dtype=np.float64), float(content.get("fps", 30.0))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise RecordingError(f"{metadata}: expected poses (N x 7) and fps ({error})") from None
    if poses.ndim != 2 or poses.shape[1] != 7 or fps <= 0:
        raise RecordingError(f"{metadata}: poses must be N x [qx, qy, qz, qw, tx, ty, tz], got {poses.shape}")
    images = {int(p.stem): p for p in (folder / "rgbd").glob("*.jpg") if p.stem.isdigit()}
    missing = [i for i in range(len(poses)) if i not in images]
    if missing:
        raise RecordingError(f"{folder / 'rgbd'}: {len(missing)} of {len(poses)} images missing, e.g. {missing[0]}.jpg")
    for i, row in enumerate(poses):
        pose = world_to_z_up(opengl_to_opencv(pose_matrix(row[4:7], row[:4])), "y")
        yield Frame(i / fps, f"{i:06d}", pose, _image_file(images[i]))
