"""Turn public datasets into the evaluation layout (``database/`` and ``queries/`` of ``@x@y@floor@heading@name@``).

IE Tower (``dataset.csv`` + ``processed_frames/``) has floor labels and no coordinates: every image gets
x = y = 0 and the floor of its label, so that at any distance threshold "positive" means "same floor", the
dataset authors' rule. Each frame is ``processed_frames/<label>/<video>_frame_<index>.jpg``: the video is
the folder plus the part of the file stem before ``_frame_``, the frame index the 1-based number after it
(frames are 1 s apart). ``exclude_window{N}.csv`` lists, for the harder protocol, the gallery frames of a
query's own video within +-N frames, which the evaluation ignores for that query.

VPR-Bench Corridor (``query/``, ``ref/``, ``ground_truth_new.npy``) has frame indices only: frame i is put
at x = i * spacing with spacing = threshold / (window + 0.5), so the +-window neighbours are exactly the
ones within the threshold (half a spacing of margin either way, whether the evaluation uses < or <=).
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import tempfile
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from textinplace.datasets.layout import (
    IMAGE_SUFFIXES,
    STREAMS_FILE,
    LayoutError,
    Pose,
    format_name,
    parse_pose,
    write_streams,
)

DEFAULT_THRESHOLD_M = 10.0
IE_TOWER_COLUMNS = ("image_path", "label", "split")
EXCLUSION_HEADER = ("query_name", "database_name")

_LABEL = re.compile(r"^(floor|basement)(\d+)$")
_FRAME = re.compile(r"^(?P<video>.+)_frame_(?P<frame>\d+)$")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def floor_from_label(label: str) -> int:
    """``floorN`` -> N, ``basementN`` -> -N (so ``basement0`` is floor 0).

    Raises:
        LayoutError: for any other label.
    """
    match = _LABEL.match(label.strip())
    if match is None:
        raise LayoutError(f"label '{label}' is neither 'floorN' nor 'basementN'")
    number = int(match.group(2))
    return number if match.group(1) == "floor" else -number


def video_and_frame(image_path: str) -> tuple[str, int]:
    """``processed_frames/floor3/f03_hallway_main_frame_000012.jpg`` -> (``floor3/f03_hallway_main``, 12).

    The video is the parent folder plus the stem before ``_frame_``, so equal stems in two folders stay apart.

    Raises:
        LayoutError: when the file name does not end in ``_frame_<index>``.
    """
    path = Path(image_path)
    match = _FRAME.match(path.stem)
    if match is None:
        raise LayoutError(f"'{image_path}': expected a file name '<video>_frame_<index>{path.suffix}'")
    return f"{path.parent.name}/{match.group('video')}", int(match.group("frame"))


def safe_token(image_path: str) -> str:
    """A file-name token for an image path: no suffix, no ``processed_frames/``, '/' -> '__', no '@'."""
    parts = list(Path(image_path).with_suffix("").parts)
    if len(parts) > 1 and parts[0] == "processed_frames":
        parts = parts[1:]
    return "__".join(_UNSAFE.sub("_", part) for part in parts)


def window_exclusions(
    query_frames: list[tuple[str, int]], database_frames: list[tuple[str, int]], window: int
) -> list[tuple[int, int]]:
    """Pairs (query index, database index) of the same video at most ``window`` frames apart."""
    if window < 0:
        raise ValueError(f"window must be >= 0, got {window}")
    by_video: dict[str, list[tuple[int, int]]] = {}
    for j, (video, frame) in enumerate(database_frames):
        by_video.setdefault(video, []).append((frame, j))
    return [
        (i, j)
        for i, (video, frame) in enumerate(query_frames)
        for other, j in by_video.get(video, [])
        if abs(other - frame) <= window
    ]


def earlier_frames(index: int, stream_length: int | None) -> range:
    """The frame indices of the stream before frame ``index``: the ``stream_length`` before it, or with
    None every earlier frame of its walk (0 means no stream).

    Raises:
        ValueError: a negative length.
    """
    if stream_length is not None and stream_length < 0:
        raise ValueError(f"stream length must be >= 0 (or all), got {stream_length}")
    return range(0 if stream_length is None else index - stream_length, index)


def _read_csv(csv_path: Path) -> list[dict[str, str]]:
    if not csv_path.is_file():
        raise LayoutError(f"{csv_path}: no such file; an IE Tower folder holds dataset.csv and processed_frames/")
    with open(csv_path, newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        columns = reader.fieldnames or []
    missing = [c for c in IE_TOWER_COLUMNS if c not in columns]
    if missing:
        raise LayoutError(f"{csv_path}: missing column(s) {', '.join(missing)}; found {', '.join(columns) or 'none'}")
    if not rows:
        raise LayoutError(f"{csv_path}: no rows")
    return rows


def _check_files(src: Path, relative: Iterable[str]) -> None:
    missing = [r for r in relative if not (src / r).is_file()]
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise LayoutError(f"{src}: {len(missing)} image file(s) listed but missing: {shown}")


def _check_unique(names: list[str], what: str) -> None:
    repeated = [n for n, count in Counter(names).items() if count > 1]
    if repeated:
        raise LayoutError(f"{what}: {len(repeated)} repeated name(s), e.g. '{repeated[0]}'")


def write_folder_atomically(out: Path, fill: Callable[[Path], None]) -> None:
    """Call ``fill`` on a temporary sibling folder of ``out``, then rename it to ``out``."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise LayoutError(f"{out}: already exists and is not an empty folder; remove it or choose another")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        tmp.chmod(0o755)
        fill(tmp)
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _place(source: Path, target: Path, link: bool) -> None:
    if link:
        os.symlink(source.resolve(), target)
    else:
        shutil.copy2(source, target)


def _write_side(folder: Path, pairs: list[tuple[Path, str]], link: bool) -> None:
    folder.mkdir()
    for source, name in pairs:
        _place(source, folder / name, link)


def import_ie_tower(src: Path, out: Path, window: int = 5, link: bool = True, stream_length: int | None = 4) -> dict:
    """Write IE Tower (``src/dataset.csv``) to ``out`` in the evaluation layout, plus ``exclude_window{window}.csv``
    and ``streams.csv``: each query's stream is the ``stream_length`` frames of its own video that precede it
    (1 s apart; gallery frames, or queries where a preceding frame is one; None: every earlier frame of
    its video, the walk so far). The exclusion file also lists, for
    each stream frame, its own video's gallery frames within +-``window``, so that in a stream's evaluation no
    frame finds its own neighbours either.

    Gallery rows go to ``database/``, query rows to ``queries/``, named ``@0.00@0.00@floor@0.0@token@.jpg``
    (token from :func:`safe_token`). Images are symlinked (``link``) or copied; ``out`` appears only when complete.
    Only the columns image_path, label and split are read.

    Returns:
        ``{"queries", "database", "excluded_pairs", "window", "videos", "queries_without_positive", "floors":
        {floor: {"label", "queries", "database"}}}``; a query is without positive when no same-floor gallery
        frame is left after the exclusions.

    Raises:
        LayoutError: missing dataset.csv, columns or image files; an unknown label or split (the row is named);
        two labels on one floor; repeated paths; a side with no image; a non-empty ``out``.
    """
    src, out = Path(src), Path(out)
    rows = _read_csv(src / "dataset.csv")
    sides: dict[str, list[tuple[str, int, tuple[str, int]]]] = {"gallery": [], "query": []}
    label_of_floor: dict[int, str] = {}
    for number, row in enumerate(rows, start=2):
        where = f"{src / 'dataset.csv'} line {number}"
        path, label, split = row["image_path"], row["label"].strip(), row["split"].strip()
        if split not in sides:
            raise LayoutError(f"{where}: split '{split}' is neither 'gallery' nor 'query'")
        try:
            floor = floor_from_label(label)
            frame = video_and_frame(path)
        except LayoutError as error:
            raise LayoutError(f"{where}: {error}") from None
        if label_of_floor.setdefault(floor, label) != label:
            raise LayoutError(f"{where}: labels '{label_of_floor[floor]}' and '{label}' both map to floor {floor}")
        sides[split].append((path, floor, frame))
    for split, entries in sides.items():
        if not entries:
            raise LayoutError(f"{src / 'dataset.csv'}: no '{split}' rows")
    _check_unique([p for entries in sides.values() for p, _, _ in entries], f"{src / 'dataset.csv'} image_path")
    _check_files(src, (p for entries in sides.values() for p, _, _ in entries))

    def named(entries: list[tuple[str, int, tuple[str, int]]]) -> list[tuple[Path, str]]:
        return [
            (src / p, format_name(Pose(0.0, 0.0, f, 0.0), safe_token(p), Path(p).suffix.lower())) for p, f, _ in entries
        ]

    database, queries = named(sides["gallery"]), named(sides["query"])
    _check_unique([n for _, n in database + queries], "image names after making them safe")
    gallery_frames = [e[2] for e in sides["gallery"]]
    pairs = window_exclusions([e[2] for e in sides["query"]], gallery_frames, window)
    name_of = {e[2]: n for e, (_, n) in zip(sides["gallery"] + sides["query"], database + queries)}
    streams = []
    for (_, _, (video, frame)), (_, name) in zip(sides["query"], queries):
        before = [f for f in earlier_frames(frame, stream_length) if (video, f) in name_of]
        streams.append((name, [name_of[video, f] for f in before], [float(frame - f) for f in before]))
    stream_frames = sorted(
        {(v, f) for (_, _, (v, frame)) in sides["query"] for f in earlier_frames(frame, stream_length)} & set(name_of)
    )
    stream_pairs = window_exclusions(stream_frames, gallery_frames, window)

    def fill(tmp: Path) -> None:
        _write_side(tmp / "database", database, link)
        _write_side(tmp / "queries", queries, link)
        with open(tmp / f"exclude_window{window}.csv", "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(EXCLUSION_HEADER)
            writer.writerows((queries[i][1], database[j][1]) for i, j in pairs)
            writer.writerows((name_of[stream_frames[i]], database[j][1]) for i, j in stream_pairs)
        write_streams(tmp / STREAMS_FILE, streams)

    write_folder_atomically(out, fill)
    q_floors = np.array([f for _, f, _ in sides["query"]])
    db_floors = np.array([f for _, f, _ in sides["gallery"]])
    positives = q_floors[:, None] == db_floors[None, :]
    if pairs:
        positives[tuple(np.array(pairs).T)] = False
    return {
        "queries": len(queries),
        "database": len(database),
        "excluded_pairs": len(pairs),
        "window": window,
        "stream_length": stream_length,
        "stream_frames": sum(len(frames) for _, frames, _ in streams),
        "videos": len({e[2][0] for entries in sides.values() for e in entries}),
        "queries_without_positive": int((~positives.any(axis=1)).sum()),
        "floors": {
            floor: {
                "label": label_of_floor[floor],
                "queries": int((q_floors == floor).sum()),
                "database": int((db_floors == floor).sum()),
            }
            for floor in sorted(label_of_floor)
        },
    }


def _indexed_images(folder: Path) -> dict[int, Path]:
    if not folder.is_dir():
        raise LayoutError(f"{folder}: no such folder; a VPR-Bench dataset holds query/, ref/ and ground_truth_new.npy")
    images = {}
    for path in sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        if not path.stem.isdigit():
            raise LayoutError(f"{path}: VPR-Bench image names are frame indices such as 0000012{path.suffix}")
        images[int(path.stem)] = path
    if not images:
        raise LayoutError(f"{folder}: no images found")
    return images


def read_vpr_bench_ground_truth(path: Path) -> dict[int, set[int]]:
    """``ground_truth_new.npy`` (object array, row = [query index, list of reference indices]) as a dict.

    The file is a pickled numpy object array: load only files you trust.
    """
    if not path.is_file():
        raise LayoutError(f"{path}: no such file; a VPR-Bench dataset holds query/, ref/ and ground_truth_new.npy")
    rows = np.load(path, allow_pickle=True)
    try:
        return {int(row[0]): {int(j) for j in np.atleast_1d(row[1])} for row in rows}
    except (TypeError, ValueError, IndexError) as error:
        raise LayoutError(f"{path}: rows must be [query index, list of reference indices] ({error})") from None


def pair_agreement(layout: set[tuple[int, int]], ground_truth: set[tuple[int, int]]) -> dict:
    """How a set of positive (query, reference) pairs compares with the ground truth's."""
    common = len(layout & ground_truth)
    union = len(layout | ground_truth)
    return {
        "gt_pairs": len(ground_truth),
        "layout_pairs": len(layout),
        "missing_pairs": len(ground_truth - layout),
        "extra_pairs": len(layout - ground_truth),
        "jaccard": common / union if union else 1.0,
    }


def import_vpr_bench(
    src: Path,
    out: Path,
    positives_window: int = 2,
    link: bool = True,
    threshold_m: float = DEFAULT_THRESHOLD_M,
    stream_length: int | None = 4,
) -> dict:
    """Write a VPR-Bench dataset (``query/``, ``ref/``, ``ground_truth_new.npy``) to ``out`` in the evaluation layout,
    with ``streams.csv``: each query's stream is the ``stream_length`` query frames before it (one second apart;
    None: every earlier one).

    Frame i (its file stem) goes to x = i * threshold_m / (positives_window + 0.5), y = 0, floor 0, so at
    ``threshold_m`` the positives of query i are references i - window ... i + window. The pairs that this
    rule gives (read back from the written names) are compared with ``ground_truth_new.npy``.

    Returns:
        ``{"queries", "database", "spacing_m", "threshold_m", "gt_pairs", "layout_pairs", "missing_pairs",
        "extra_pairs", "jaccard", "queries_matching_gt"}``: missing = in the ground truth only, extra = in the
        layout only, queries_matching_gt = queries whose positive set equals the ground truth's exactly.

    Raises:
        LayoutError: a missing folder or ground truth, non-numeric image names, ground-truth indices with no
        image, a non-empty ``out``.
    """
    src, out = Path(src), Path(out)
    if positives_window < 0:
        raise ValueError(f"positives_window must be >= 0, got {positives_window}")
    queries, references = _indexed_images(src / "query"), _indexed_images(src / "ref")
    truth = read_vpr_bench_ground_truth(src / "ground_truth_new.npy")
    unknown = sorted(set(truth) - set(queries)) + sorted({j for js in truth.values() for j in js} - set(references))
    if unknown:
        raise LayoutError(f"{src / 'ground_truth_new.npy'}: indices with no image, e.g. {unknown[:5]}")
    spacing = threshold_m / (positives_window + 0.5)

    def named(images: dict[int, Path]) -> list[tuple[Path, str]]:
        return [(p, format_name(Pose(i * spacing, 0.0, 0, 0.0), p.stem, p.suffix.lower())) for i, p in images.items()]

    database, query_names = named(references), named(queries)
    name_of = {i: n for i, (_, n) in zip(queries, query_names)}
    streams = []
    for i in queries:  # the same names are in database/: say the side
        before = [j for j in earlier_frames(i, stream_length) if j in name_of]
        streams.append((name_of[i], [f"queries/{name_of[j]}" for j in before], [float(i - j) for j in before]))

    def fill(tmp: Path) -> None:
        _write_side(tmp / "database", database, link)
        _write_side(tmp / "queries", query_names, link)
        write_streams(tmp / STREAMS_FILE, streams)

    q_x = np.array([parse_pose(n).x for _, n in query_names])
    db_x = np.array([parse_pose(n).x for _, n in database])
    near = np.abs(q_x[:, None] - db_x[None, :]) <= threshold_m
    q_index, db_index = list(queries), list(references)
    layout_sets = {q_index[i]: {db_index[j] for j in np.flatnonzero(row)} for i, row in enumerate(near)}
    agreement = pair_agreement(
        {(i, j) for i, js in layout_sets.items() if i in truth for j in js},
        {(i, j) for i, js in truth.items() for j in js},
    )
    write_folder_atomically(out, fill)
    return {
        "queries": len(query_names),
        "database": len(database),
        "spacing_m": spacing,
        "threshold_m": threshold_m,
        **agreement,
        "queries_matching_gt": sum(layout_sets[i] == js for i, js in truth.items()),
    }
