"""ROS bags in and out, without a ROS install (``rosbags``): ROS 1 ``.bag``, ROS 2 folders, bare ``.db3``/``.mcap``.

:func:`read_bag` yields an image topic's frames in the bag's order, each with the pose of the camera at
its header stamp, interpolated (:class:`~textinplace.recordings.track.PoseTrack`) from one of:

- a pose topic: ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped`` or
  ``PoseWithCovarianceStamped`` (the robot's body pose: x ahead, z up; the camera looks along x, turned
  by ``camera_yaw`` at selection, unless the odometry's child frame is an ``*_optical_frame``);
- a transform chain from ``/tf`` and ``/tf_static``, PARENT down to CHILD (CHILD a body or an optical frame
  by the same naming rule, REP 103).

Images: ``sensor_msgs/msg/Image`` (rgb8, bgr8, mono8, mono16, bayer_*, and the others ``rosbags.image``
converts) and ``sensor_msgs/msg/CompressedImage``, decoded only when a frame is used.

:func:`write_bag` writes frames and their poses as a bag (tests, benchmarks, replays); :class:`AnswerWriter`
writes a stream's answers as a ROS 2 bag.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from textinplace.recordings.conventions import body_to_optical
from textinplace.recordings.track import Frame, PoseTrack, RecordingError

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
)
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
OPTICAL_SUFFIXES = ("_optical_frame", "_optical")
POSE_TOPIC = "/textinplace/pose"
FLOOR_TOPIC = "/textinplace/floor"


def is_bag(path: str | Path) -> bool:
    """A ROS 1 ``.bag`` file, a bare ``.db3``/``.mcap`` file, or a ROS 2 bag folder (with ``metadata.yaml``)."""
    path = Path(path)
    return (path.is_file() and path.suffix.lower() in BAG_SUFFIXES) or (path / "metadata.yaml").is_file()


def is_optical(frame_id: str) -> bool:
    """Whether a frame name is a camera's optical frame (z ahead, REP 103's ``*_optical_frame``)."""
    return frame_id.endswith(OPTICAL_SUFFIXES)


def _stamp(message, fallback_ns: int) -> float:
    """A message's header stamp in seconds (the bag's receive time when the stamp is zero)."""
    stamp = message.header.stamp
    ns = stamp.sec * 1_000_000_000 + stamp.nanosec
    return (ns or fallback_ns) / 1e9


def _unreadable(path: Path, error: Exception) -> RecordingError:
    return RecordingError(
        f"{path}: cannot read this bag ({type(error).__name__}: {error}); is it truncated or not a ROS bag?"
    )


@contextmanager
def open_bag(path: str | Path):
    """An open ``rosbags`` ``AnyReader`` on a bag; every failure to read it is one :class:`RecordingError`.

    Raises:
        RecordingError: no such bag, a bag that is not one, truncated or corrupt (the file is named).
    """
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not is_bag(path):
        raise RecordingError(
            f"{path}: not a ROS bag (a .bag file, a ROS 2 bag folder with metadata.yaml, or a .db3/.mcap file)"
        )
    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as error:  # rosbags, sqlite, mcap, struct and zstd errors all mean "cannot read it"
        raise _unreadable(path, error) from None
    try:
        yield reader
    finally:
        reader.close()


def _messages(reader, path: Path, connections) -> Iterator[tuple[int, object, object]]:
    """(receive time ns, message, connection) of ``connections``, in the bag's order; read errors name the bag."""
    try:
        for connection, timestamp, raw in reader.messages(connections=connections):
            yield timestamp, reader.deserialize(raw, connection.msgtype), connection
    except Exception as error:
        raise _unreadable(path, error) from None


def _topic(reader, path: Path, topic: str, types: tuple[str, ...], what: str) -> list:
    """The connections of ``topic``; an unknown topic or another type lists the bag's topics."""
    listing = ", ".join(f"{name} ({info.msgtype}, {info.msgcount} messages)" for name, info in reader.topics.items())
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        raise RecordingError(f"{path}: no topic {topic!r}; its topics: {listing or 'none'}")
    wrong = sorted({c.msgtype for c in connections} - set(types))
    if wrong:
        raise RecordingError(f"{path}: topic {topic} is {wrong[0]}, expected {what} ({', '.join(types)})")
    return connections


def _pose_track(reader, path: Path, topic: str) -> tuple[PoseTrack, bool]:
    """The poses of a pose topic and whether they are a camera's optical frame's."""
    times, positions, rotations, optical = [], [], [], False
    for timestamp, message, connection in _messages(reader, path, _topic(reader, path, topic, POSE_TYPES, "poses")):
        msgtype = connection.msgtype
        pose = message.pose if msgtype == "geometry_msgs/msg/PoseStamped" else message.pose.pose
        times.append(_stamp(message, timestamp))
        positions.append((pose.position.x, pose.position.y, pose.position.z))
        rotations.append((pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w))
        optical = msgtype == "nav_msgs/msg/Odometry" and is_optical(message.child_frame_id)
    return PoseTrack(times, positions, rotations, f"{path} {topic}"), optical


class TransformChain:
    """The transform from ``parent`` down to ``child`` through ``/tf`` and ``/tf_static``, at any time."""

    def __init__(self, reader, path: Path, parent: str, child: str):
        links: dict[tuple[str, str], list] = {}
        static: set[tuple[str, str]] = set()
        connections = [c for c in reader.connections if c.topic in TF_TOPICS and c.msgtype == TF_TYPE]
        if not connections:
            raise RecordingError(f"{path}: no /tf or /tf_static topic to take the {parent} -> {child} chain from")
        for timestamp, message, connection in _messages(reader, path, connections):
            for transform in message.transforms:
                key = (transform.header.frame_id.lstrip("/"), transform.child_frame_id.lstrip("/"))
                t, r = transform.transform.translation, transform.transform.rotation
                links.setdefault(key, []).append((_stamp(transform, timestamp), (t.x, t.y, t.z), (r.x, r.y, r.z, r.w)))
                if connection.topic == "/tf_static":
                    static.add(key)
        parent_of = {c: p for p, c in links}
        chain, frame = [], child.lstrip("/")
        while frame != parent.lstrip("/"):
            if frame not in parent_of:
                frames = sorted({f for key in links for f in key})
                raise RecordingError(
                    f"{path}: no transform chain from {parent} to {child} in /tf (frames: {', '.join(frames)})"
                )
            chain.append((parent_of[frame], frame))
            frame = parent_of[frame]
        self.links = [
            (PoseTrack(*zip(*links[key]), f"{path} tf {key[0]}->{key[1]}"), key in static) for key in reversed(chain)
        ]
        self.optical = is_optical(child)

    def at(self, t: float, max_gap_s: float) -> np.ndarray | None:
        """(4, 4) parent-from-child at ``t``; None when a moving link has no transform within ``max_gap_s``."""
        pose = np.eye(4)
        for track, static in self.links:
            link = track.at(t, np.inf if static else max_gap_s)
            if link is None:
                return None
            pose = pose @ link
        return pose


def _decoder(message, path: Path, topic: str, t: float):
    def decode() -> np.ndarray:
        from rosbags.image import ImageError, message_to_cvimage

        try:
            image = message_to_cvimage(message, "rgb8")
        except ImageError as error:
            encoding = getattr(message, "encoding", getattr(message, "format", "?"))
            raise RecordingError(
                f"{path}: {topic} at t={t:.3f} s: encoding {encoding!r} not supported ({error})"
            ) from None
        except Exception as error:  # a CompressedImage that does not decode
            raise RecordingError(f"{path}: {topic} at t={t:.3f} s: the image does not decode ({error})") from None
        return np.ascontiguousarray(image, dtype=np.uint8)

    return decode


def read_bag(
    path: str | Path,
    image_topic: str,
    pose_topic: str | None = None,
    tf: tuple[str, str] | None = None,
    max_gap_s: float = 0.1,
) -> Iterator[Frame]:
    """The frames of ``image_topic`` in the bag's order, with the camera pose from ``pose_topic`` or the
    ``tf`` chain (PARENT, CHILD) at each image's stamp (None beyond ``max_gap_s``; neither: no poses).

    Raises:
        RecordingError: an unreadable bag, an unknown topic (the bag's topics are listed), a topic of another
            type, an image encoding that cannot be converted, no image with a pose near it (how many and why).
    """
    path = Path(path)
    if pose_topic and tf:
        raise ValueError("give a pose topic or a tf chain, not both")
    with open_bag(path) as reader:
        connections = _topic(reader, path, image_topic, IMAGE_TYPES, "images")
        if pose_topic:
            source, optical = _pose_track(reader, path, pose_topic)
            where = f"{pose_topic} ({len(source)} poses, {source.times[0]:.3f}-{source.times[-1]:.3f} s)"
        elif tf:
            source = TransformChain(reader, path, *tf)
            optical, where = source.optical, f"the tf chain {tf[0]} -> {tf[1]}"
        images = posed = 0
        for timestamp, message, _ in _messages(reader, path, connections):
            t = _stamp(message, timestamp)
            pose = source.at(t, max_gap_s) if (pose_topic or tf) else None
            if pose is not None and not optical:
                pose = body_to_optical(pose)
            images, posed = images + 1, posed + (pose is not None)
            yield Frame(t, f"{t:.3f}".replace(".", "_"), pose, _decoder(message, path, image_topic, t))
    if (pose_topic or tf) and images and not posed:
        raise RecordingError(
            f"{path}: none of the {images} images on {image_topic} has a pose within --max-gap {max_gap_s} s "
            f"of its stamp in {where}; all {images} skipped (clocks apart? a larger --max-gap?)"
        )


# --- writing -------------------------------------------------------------------------------------------


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(store, t: float, frame_id: str, ros1: bool):
    sec = int(np.floor(t))
    time = store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=min(999_999_999, round((t - sec) * 1e9)))
    header = store.types["std_msgs/msg/Header"]
    return header(seq=0, stamp=time, frame_id=frame_id) if ros1 else header(stamp=time, frame_id=frame_id)


def _pose_fields(store, pose: np.ndarray):
    """geometry_msgs Pose of a (4, 4) transform."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    types = store.types
    return types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        orientation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
    )


@contextmanager
def _new_bag(out: Path, ros1: bool = False):
    """A writer whose bag appears at ``out`` only when complete: ``.bag`` (ROS 1), ``.mcap``/``.db3`` (a bare
    ROS 2 storage file), anything else a ROS 2 bag folder (MCAP). Yields (writer, typestore, serialize).

    Raises:
        RecordingError: ``out`` exists (nothing is overwritten).
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin, Writer

    if out.exists():
        raise RecordingError(f"{out}: already exists; choose another path (nothing is overwritten)")
    suffix = out.suffix.lower()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    store = _typestore(ros1)
    try:
        bag = tmp / ("bag.bag" if ros1 else "bag")
        if ros1:
            writer = Writer1(bag)
        else:
            storage = StoragePlugin.SQLITE3 if suffix == ".db3" else StoragePlugin.MCAP
            writer = Writer(bag, version=8, storage_plugin=storage)
        serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
        writer.open()
        try:
            yield writer, store, serialize
        finally:
            writer.close()
        if ros1:
            bag.rename(out)
        elif suffix in (".mcap", ".db3"):
            (bag / f"bag{suffix}").rename(out)
        else:
            bag.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_bag(
    out: str | Path,
    frames: Iterable[tuple[float, np.ndarray, np.ndarray | None]],
    image_topic: str = "/camera/image_raw",
    pose_topic: str = "/odom",
    compressed: bool = False,
    encoding: str = "rgb8",
) -> Path:
    """Write (seconds, RGB uint8 (H, W, 3), (4, 4) body pose or None) as a bag: images on ``image_topic``
    (``sensor_msgs/Image`` in ``encoding`` rgb8, bgr8 or mono8, or JPEG ``CompressedImage``) and each pose as
    ``nav_msgs/Odometry`` on ``pose_topic``, both stamped with the frame's time. ``out``: see :func:`_new_bag`."""
    import cv2

    out = Path(out)
    ros1 = out.suffix.lower() == ".bag"
    with _new_bag(out, ros1) as (writer, store, serialize):
        kind = IMAGE_TYPES[1] if compressed else IMAGE_TYPES[0]
        images = writer.add_connection(image_topic, kind, typestore=store)
        odometry = writer.add_connection(pose_topic, POSE_TYPES[0], typestore=store)
        types = store.types
        for t, image, pose in frames:
            header, ns = _header(store, t, "camera", ros1), round(t * 1e9)
            if compressed:
                data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
                message = types[kind](header=header, format="jpeg", data=data.reshape(-1))
            else:
                pixels = {
                    "rgb8": image,
                    "bgr8": image[..., ::-1],
                    "mono8": cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[..., None],
                }[encoding]
                height, width, channels = pixels.shape
                message = types[kind](
                    header=header,
                    height=height,
                    width=width,
                    encoding=encoding,
                    is_bigendian=0,
                    step=width * channels,
                    data=np.ascontiguousarray(pixels).reshape(-1),
                )
            writer.write(images, ns, serialize(message, kind))
            if pose is not None:
                covariance = types["geometry_msgs/msg/PoseWithCovariance"](
                    pose=_pose_fields(store, pose), covariance=np.zeros(36)
                )
                zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                twist = types["geometry_msgs/msg/TwistWithCovariance"](
                    twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
                )
                message = types[POSE_TYPES[0]](
                    header=_header(store, t, "map", ros1), child_frame_id="base_link", pose=covariance, twist=twist
                )
                writer.write(odometry, ns, serialize(message, POSE_TYPES[0]))
    return out


class AnswerWriter:
    """A stream's answers as a ROS 2 bag (``ros2 bag play``, Foxglove): ``geometry_msgs/msg/PoseWithCovarianceStamped``
    on ``/textinplace/pose`` (in the pose block's frame: the building's ``BUILDING/map``, ``map`` for a map
    without a building) and ``std_msgs/msg/String`` on ``/textinplace/floor`` holding JSON
    ``{"floor", "confidence", "texts"}`` (and ``"building"`` in a map of several buildings), both stamped
    with the frame's own stamp.

    Use as a context manager; ``out`` (``.mcap``/``.db3`` file or a bag folder) appears only when it closes
    without an error.
    """

    def __init__(self, out: str | Path):
        self.out = Path(out)
        self.count = 0

    def __enter__(self) -> AnswerWriter:
        self._context = _new_bag(self.out)
        self.writer, self.store, self.serialize = self._context.__enter__()
        self.pose = self.writer.add_connection(POSE_TOPIC, POSE_TYPES[2], typestore=self.store)
        self.floor = self.writer.add_connection(FLOOR_TOPIC, "std_msgs/msg/String", typestore=self.store)
        return self

    def __exit__(self, *exc) -> bool:
        return bool(self._context.__exit__(*exc))

    def write(
        self,
        stamp_s: float,
        pose: dict | None,
        floor: int | None,
        confidence: float,
        texts: list[str],
        building: str | None = None,
    ) -> None:
        """One answer: ``pose`` a ``PoseWithCovarianceStamped`` as a dict (the service's ``pose`` block),
        None when the answer has no candidate (then only the floor topic gets a message)."""
        types, ns = self.store.types, round(stamp_s * 1e9)
        if pose is not None:
            block = pose["pose"]
            position, orientation = block["pose"]["position"], block["pose"]["orientation"]
            message = types[POSE_TYPES[2]](
                header=_header(self.store, stamp_s, pose["header"]["frame_id"], False),
                pose=types["geometry_msgs/msg/PoseWithCovariance"](
                    pose=types["geometry_msgs/msg/Pose"](
                        position=types["geometry_msgs/msg/Point"](**position),
                        orientation=types["geometry_msgs/msg/Quaternion"](**orientation),
                    ),
                    covariance=np.asarray(block["covariance"], dtype=np.float64),
                ),
            )
            self.writer.write(self.pose, ns, self.serialize(message, POSE_TYPES[2]))
        answer = {"floor": floor, "confidence": round(confidence, 4), "texts": texts}
        text = json.dumps(answer if building is None else {"building": building, **answer})
        self.writer.write(
            self.floor, ns, self.serialize(types["std_msgs/msg/String"](data=text), "std_msgs/msg/String")
        )
        self.count += 1
