"""A recording's selected frames written as one side of the evaluation layout, all or nothing.

``OUT/database/`` (a mapping run) or ``OUT/queries/`` plus ``OUT/streams.csv`` (a query run: each
query's stream is the frames kept before it), images named ``@x@y@floor@heading@NNNNNN_name@.jpg`` (or ``.png``),
and ``OUT/import.json``: the source and the selection's summary. ``OUT`` appears only when complete.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from PIL import Image

from textinplace.datasets.importers import write_folder_atomically
from textinplace.datasets.layout import STREAMS_FILE, format_name, write_streams
from textinplace.recordings.selection import FloorRule, SelectionConfig, Summary, select_frames
from textinplace.recordings.track import Frame, RecordingError

SIDES = ("database", "queries")
SUMMARY_FILE = "import.json"


def write_run(
    frames: Iterable[Frame],
    out: str | Path,
    source: str,
    side: str = "database",
    selection: SelectionConfig | None = None,
    floors: FloorRule | None = None,
    stream_length: int = 4,
    stream_gap_s: float | None = None,
    quality: int = 95,
    suffix: str = ".jpg",
) -> dict:
    """Select ``frames`` (:func:`~textinplace.recordings.selection.select_frames`) and write them to ``out``.

    Args:
        source: what the frames came from, for ``import.json`` and messages.
        side: ``database`` or ``queries``.
        stream_length: queries: how many kept frames before each query its stream lists.
        stream_gap_s: queries: a pause longer than this starts a new stream (no frame before it is listed).
        suffix: ``.jpg`` (at ``quality``) or ``.png`` (lossless: the frames exactly as the recording decoded them).

    Returns:
        ``import.json``'s content: ``{"source", "side", "selection": Summary.to_dict(), "summary": line}``.

    Raises:
        RecordingError: no frame kept (the message says why they were dropped); LayoutError: a non-empty ``out``.
    """
    if suffix not in (".jpg", ".png"):
        raise ValueError(f"image suffix {suffix!r}: choose .jpg or .png")
    if side not in SIDES:
        raise ValueError(f"side {side!r}: choose database or queries")
    if stream_length < 0:
        raise ValueError(f"stream length must be >= 0, got {stream_length}")
    selection, floors = selection or SelectionConfig(), floors or FloorRule()
    summary = Summary()
    report: dict = {}

    def fill(tmp: Path) -> None:
        folder = tmp / side
        folder.mkdir()
        kept: list[tuple[str, float]] = []
        for frame, pose, image in select_frames(frames, selection, floors, summary):
            name = format_name(pose, f"{len(kept):06d}_{frame.name}", suffix)
            Image.fromarray(image).save(folder / name, quality=quality)  # PNG ignores the quality
            kept.append((name, frame.timestamp))
        if not kept:
            raise RecordingError(f"{source}: no frame kept: {summary.line()}")
        if side == "queries":
            rows, start = [], 0
            for i, (name, t) in enumerate(kept):
                if stream_gap_s is not None and i and t - kept[i - 1][1] > stream_gap_s:
                    start = i
                before = [(n, t - s) for n, s in kept[max(start, i - stream_length) : i] if s < t]
                rows.append((name, [n for n, _ in before], [s for _, s in before]))
            write_streams(tmp / STREAMS_FILE, rows)
        report.update(source=source, side=side, selection=summary.to_dict(), summary=summary.line())
        (tmp / SUMMARY_FILE).write_text(json.dumps(report, indent=1))

    write_folder_atomically(Path(out), fill)
    return report
