"""Localise a recording as one stream, write its answers as a ROS 2 bag, and score them when it has poses.

Each frame goes through :class:`~textinplace.stream.Stream` in the recording's order with its own stamp
(a pause longer than ``reset_gap_s`` starts the stream over). Each answer becomes the service's
``PoseWithCovarianceStamped`` (:func:`textinplace.service.pose.pose_message`: the best candidate on the
answered floor, z = floor x floor height, the candidates' spread as covariance) stamped with the frame's
stamp. When the frames carry ground-truth poses, an answer is correct at 1 when its top candidate is on the
frame's floor within ``threshold_m`` metres (the evaluation's positives), so Recall@1 is ``eval``'s.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import numpy as np

from textinplace.api import Localizer
from textinplace.config import ServiceConfig
from textinplace.datasets.layout import Pose
from textinplace.recordings.bags import AnswerWriter
from textinplace.recordings.selection import FloorRule, SelectionConfig, Summary, select_frames
from textinplace.recordings.track import Frame
from textinplace.service.pose import map_frame, pose_message
from textinplace.stream import Stream


def _all_frames(frames: Iterable[Frame]):
    for frame in frames:
        yield frame, None, frame.load()


def localize_recording(
    localizer: Localizer,
    frames: Iterable[Frame],
    out: str | Path | None = None,
    ground_truth: FloorRule | None = None,
    camera_yaw_deg: float = 0.0,
    threshold_m: float = 10.0,
    reset_gap_s: float | None = None,
    top: int = 5,
    floor_height_m: float = ServiceConfig().floor_height_m,
    heights: bool = False,
) -> dict:
    """Answer every frame of a recording as one stream.

    Args:
        frames: in time order (:func:`~textinplace.recordings.bags.read_bag` or a file reader).
        out: where the answers bag goes (``.mcap``, ``.db3`` or a bag folder); None: no bag.
        ground_truth: the floors of the frames' own poses; given, the frames without a pose are skipped
            (counted) and the answers are scored.
        camera_yaw_deg: the ground truth's heading offset (reported per frame only).
        floor_height_m: metres per floor, for the answers' z and the stream's climbs.
        heights: each frame's pose z (the robot's odometry) goes to the stream as the camera's height,
            so a lift ride moves the floor belief as far as it climbed.

    Returns:
        ``{"frames", "answered", "answers": [per frame: t, name, floor, confidence, x, y, top, texts
        (+ truth, correct, error_m)], "bag", "messages"}`` and, with ground truth, ``"selection"`` (what
        was skipped), ``"recall_at_1"`` (percent), ``"floor_accuracy"`` (percent), ``"position_error_m"``
        (median and mean over the answers on the right floor).
    """
    config = ServiceConfig(stream=replace(localizer.stream_config, floor_height_m=floor_height_m))
    summary = Summary()
    if ground_truth is not None:  # every posed frame: none dropped as near the last or blurred
        selection = SelectionConfig(every_m=0.0, every_deg=0.0, blur_threshold=0.0, camera_yaw_deg=camera_yaw_deg)
        items = select_frames(frames, selection, ground_truth, summary)
    else:
        items = _all_frames(frames)
    stream = Stream(localizer, config.stream)
    answers: list[dict] = []
    writer = AnswerWriter(out) if out is not None else None
    last_t, pushed = None, 0
    with writer or nullcontext():
        for frame, truth, image in items:
            pushed += 1
            if reset_gap_s is not None and last_t is not None and frame.timestamp - last_t > reset_gap_s:
                stream.reset()
            last_t = frame.timestamp
            height = float(frame.pose[2, 3]) if heights and frame.pose is not None else None
            answer = stream.push(image, frame.timestamp, name=frame.name, top=top, height_m=height)
            if answer is None:
                continue
            frame_id = map_frame(answer.building or localizer.store.building)  # the building's map frame
            message = pose_message(answer.candidates, answer.floor, frame.timestamp, config, frame_id)
            if writer is not None:
                pose = None if message is None else message.model_dump()
                writer.write(
                    frame.timestamp, pose, answer.floor, answer.confidence, answer.query_texts, answer.building
                )
            best = answer.candidates[0].pose if answer.candidates else None
            entry = {
                "t": frame.timestamp,
                "name": frame.name,
                **({} if answer.building is None else {"building": answer.building}),
                "floor": answer.floor,
                "confidence": round(answer.confidence, 4),
                "x": None if message is None else message.pose.pose.position.x,
                "y": None if message is None else message.pose.pose.position.y,
                "top": answer.candidates[0].key if answer.candidates else None,
                "texts": answer.query_texts,
            }
            if truth is not None:
                entry |= _score(truth, best, entry, threshold_m)
            answers.append(entry)
    result = {
        "frames": summary.frames if ground_truth is not None else pushed,
        "answered": len(answers),
        "answers": answers,
        "bag": None if out is None else str(out),
        "messages": 0 if writer is None else writer.count,
    }
    if ground_truth is not None:
        right_floor = [a["error_m"] for a in answers if a["floor"] == a["truth"]["floor"] and a["error_m"] is not None]
        result |= {
            "selection": summary.to_dict(),
            "recall_at_1": round(100.0 * float(np.mean([a["correct"] for a in answers])), 2) if answers else 0.0,
            "floor_accuracy": round(100.0 * float(np.mean([a["floor"] == a["truth"]["floor"] for a in answers])), 2)
            if answers
            else 0.0,
            "position_error_m": {
                "median": round(float(np.median(right_floor)), 2) if right_floor else None,
                "mean": round(float(np.mean(right_floor)), 2) if right_floor else None,
            },
        }
    return result


def _score(truth: Pose, best: Pose | None, entry: dict, threshold_m: float) -> dict:
    """The ground truth of one answer and whether its top candidate is a positive (same floor, near)."""
    error = None if entry["x"] is None else math.hypot(entry["x"] - truth.x, entry["y"] - truth.y)
    near = best is not None and math.hypot(best.x - truth.x, best.y - truth.y) <= threshold_m
    return {
        "truth": {"x": truth.x, "y": truth.y, "floor": truth.floor, "heading": truth.heading},
        "correct": bool(near and best.floor == truth.floor),
        "error_m": None if error is None else round(error, 3),
    }
