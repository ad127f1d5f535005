"""Training data sources turned into (image path, class id) lists.

Three sources, one rule each for what makes a class (a "place"):

* ``gsv``: the GSV-Cities layout, ``Dataframes/<city>.csv`` (columns place_id, year, month, northdeg,
  city_id, lat, lon, panoid) and ``Images/<city_id>/<name>.jpg``; a class is a place_id of one city.
* ``poses``: images with poses (an evaluation-layout folder's ``database/`` and ``queries/``, or a CSV
  ``path,x,y,heading[,floor]``), grouped CosPlace-style into
  ``(floor, floor(x / M), floor(y / M), floor(heading / alpha))``.
* ``videos``: label-only data such as IE Tower: frames ``<video>_frame_<n>`` of one video with the same
  ``(n - 1) // W`` form a class (W consecutive frames, 1 s apart in IE Tower).

Classes with fewer than ``min_images`` distinct images are dropped in every case.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from textinplace.datasets.importers import video_and_frame
from textinplace.datasets.layout import LayoutError, Pose, list_images, parse_pose
from textinplace.training.config import TrainConfig

GSV_COLUMNS = ("place_id", "year", "month", "northdeg", "city_id", "lat", "lon", "panoid")


@dataclass(frozen=True)
class Samples:
    """Training images and their classes: ``paths`` (N,), ``labels`` (N,) int64 in ``0 .. len(classes) - 1``,
    ``classes`` the key each id stands for (for logs and model cards)."""

    paths: tuple[Path, ...]
    labels: np.ndarray
    classes: tuple[Hashable, ...]

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def summary(self) -> dict[str, int]:
        return {"images": len(self.paths), "classes": self.num_classes}


def group(paths: Sequence[Path], keys: Sequence[Hashable], min_images: int = 4) -> Samples:
    """Samples whose class ids number the distinct ``keys`` (in order of first appearance), dropping the
    keys with fewer than ``min_images`` images.

    Raises:
        LayoutError: when no class is left.
    """
    if len(paths) != len(keys):
        raise ValueError(f"{len(paths)} paths for {len(keys)} keys")
    counts = Counter(keys)
    ids: dict[Hashable, int] = {}
    kept_paths, labels = [], []
    for path, key in zip(paths, keys):
        if counts[key] < min_images:
            continue
        labels.append(ids.setdefault(key, len(ids)))
        kept_paths.append(Path(path))
    if not ids:
        raise LayoutError(
            f"no class has {min_images} or more images ({len(paths)} images in {len(counts)} classes); "
            "use larger classes (cell_m, heading_deg, window) or a smaller min_images"
        )
    return Samples(tuple(kept_paths), np.asarray(labels, dtype=np.int64), tuple(ids))


def pose_class(pose: Pose, cell_m: float = 2.0, heading_deg: float = 30.0) -> tuple[int, int, int, int]:
    """CosPlace's class of a pose: (floor, x // M, y // M, heading // alpha); an unknown heading counts as 0."""
    if cell_m <= 0 or heading_deg <= 0:
        raise ValueError(f"cell_m and heading_deg must be positive, got {cell_m} and {heading_deg}")
    heading = (pose.heading or 0.0) % 360.0
    return pose.floor, math.floor(pose.x / cell_m), math.floor(pose.y / cell_m), math.floor(heading / heading_deg)


def video_class(image_path: str | Path, window: int = 5) -> tuple[str, int]:
    """(video, window index) of a frame ``<video>_frame_<n>``: frames 1..W are window 0, W+1..2W window 1...

    Raises:
        LayoutError: a name without ``_frame_<n>``.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    video, frame = video_and_frame(str(image_path))
    return video, (frame - 1) // window


def read_pose_csv(csv_path: Path) -> tuple[list[Path], list[Pose]]:
    """A CSV with columns path, x, y, heading and optionally floor; paths relative to the CSV's folder.

    Raises:
        LayoutError: missing columns, unreadable numbers or missing files (the row is named).
    """
    with open(csv_path, newline="", encoding="utf-8-sig") as handle:
        reader = csv.DictReader(handle)
        rows = list(reader)
        columns = reader.fieldnames or []
    missing = [c for c in ("path", "x", "y", "heading") if c not in columns]
    if missing:
        raise LayoutError(f"{csv_path}: missing column(s) {', '.join(missing)}; expected path,x,y,heading[,floor]")
    paths, poses = [], []
    for line, row in enumerate(rows, start=2):
        try:
            pose = Pose(float(row["x"]), float(row["y"]), int(row.get("floor") or 0), float(row["heading"]))
        except ValueError as error:
            raise LayoutError(f"{csv_path} line {line}: {error}") from None
        path = csv_path.parent / row["path"]
        if not path.is_file():
            raise LayoutError(f"{csv_path} line {line}: image {path} not found")
        paths.append(path)
        poses.append(pose)
    return paths, poses


def pose_sources(source: str | Path | Sequence[str | Path]) -> list[Path]:
    """The buildings ``source`` names: one folder or CSV, several, or a training set's root
    (:mod:`textinplace.synth.trainset`: its finished ``b*/`` buildings)."""
    if isinstance(source, (str, Path)):
        source = Path(source)
        if (source / "trainset.json").is_file():
            from textinplace.synth.trainset import building_folders

            return building_folders(source)
        return [source]
    return [Path(s) for s in source]


def _read_poses(source: Path) -> tuple[list[Path], list[Pose]]:
    if source.is_dir():
        sides = [source / s for s in ("database", "queries") if (source / s).is_dir()]
        paths = [p for side in sides or [source] for p in list_images(side)]
        return paths, [parse_pose(p) for p in paths]
    return read_pose_csv(source)


def pose_samples(
    source: str | Path | Sequence[str | Path],
    floors: Sequence[int] = (),
    cell_m: float = 2.0,
    heading_deg: float = 30.0,
    min_images: int = 4,
) -> Samples:
    """Classes from poses: an evaluation-layout folder (both sides) or a CSV ``path,x,y,heading[,floor]``;
    or several of them / a training set's root (:func:`pose_sources`), each its own building: a class
    never spans two buildings (its key starts with the building's index)."""
    sources = pose_sources(source)
    if not sources:
        raise LayoutError(f"{source}: no building to read poses from")
    paths, keys = [], []
    for index, one in enumerate(sources):
        for path, pose in zip(*_read_poses(one)):
            if not floors or pose.floor in floors:
                key = pose_class(pose, cell_m, heading_deg)
                paths.append(path)
                keys.append(key if len(sources) == 1 else (index, *key))
    return group(paths, keys, min_images)


def video_samples(source: str | Path, labels: Sequence[str] = (), window: int = 5, min_images: int = 4) -> Samples:
    """Classes from frame indices: a folder of ``<video>_frame_<n>`` images, or a CSV with an ``image_path``
    column (relative to the CSV's folder) and, to filter with ``labels``, a ``label`` column."""
    source = Path(source)
    if source.is_dir():
        if labels:
            raise ValueError("labels select rows of a CSV; pass the CSV, or a folder without labels")
        paths = list_images(source)
    else:
        with open(source, newline="", encoding="utf-8-sig") as handle:
            rows = list(csv.DictReader(handle))
        if rows and "image_path" not in rows[0]:
            raise LayoutError(f"{source}: no 'image_path' column")
        if labels and rows and "label" not in rows[0]:
            raise LayoutError(f"{source}: labels given but the CSV has no 'label' column")
        paths = [source.parent / r["image_path"] for r in rows if not labels or r["label"].strip() in labels]
        absent = [p for p in paths if not p.is_file()]
        if absent:
            raise LayoutError(f"{source}: {len(absent)} listed image(s) missing, e.g. {absent[0]}")
    if not paths:
        raise LayoutError(f"{source}: no images{' with labels ' + ', '.join(labels) if labels else ''}")
    return group(paths, [video_class(p, window) for p in paths], min_images)


def gsv_image_name(row: dict[str, str]) -> str:
    """GSV-Cities' file name ``city_placeid_year_month_northdeg_lat_lon_panoid.jpg`` of a Dataframes row."""
    return (
        "_".join(
            (
                row["city_id"],
                str(int(row["place_id"])).zfill(7),
                str(int(row["year"])).zfill(4),
                str(int(row["month"])).zfill(2),
                str(int(float(row["northdeg"]))).zfill(3),
                str(float(row["lat"])),
                str(float(row["lon"])),
                row["panoid"],
            )
        )
        + ".jpg"
    )


def gsv_cities_samples(root: str | Path, cities: Sequence[str] = (), min_images: int = 4) -> Samples:
    """Classes = (city, place_id) of the GSV-Cities layout.

    Raises:
        LayoutError: no Dataframes folder, an unknown city, missing columns or image files.
    """
    root = Path(root)
    frames = root / "Dataframes"
    if not frames.is_dir():
        raise LayoutError(f"{root}: no Dataframes/ folder; the GSV-Cities layout is Dataframes/<city>.csv + Images/")
    csvs = [frames / f"{c}.csv" for c in cities] if cities else sorted(frames.glob("*.csv"))
    paths, keys = [], []
    for csv_path in csvs:
        if not csv_path.is_file():
            raise LayoutError(f"{csv_path}: no such city dataframe")
        with open(csv_path, newline="", encoding="utf-8-sig") as handle:
            reader = csv.DictReader(handle)
            missing = [c for c in GSV_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise LayoutError(f"{csv_path}: missing column(s) {', '.join(missing)}")
            for row in reader:
                path = root / "Images" / row["city_id"] / gsv_image_name(row)
                if not path.is_file():
                    raise LayoutError(f"{csv_path}: image {path} not found")
                paths.append(path)
                keys.append((csv_path.stem, int(row["place_id"])))
    return group(paths, keys, min_images)


def load_samples(config: TrainConfig) -> Samples:
    """The training samples that ``config`` names."""
    if config.source == "gsv":
        return gsv_cities_samples(config.data, config.cities, config.min_images)
    if config.source == "poses":
        return pose_samples(config.data, config.floors, config.cell_m, config.heading_deg, config.min_images)
    if config.source == "videos":
        return video_samples(config.data, config.labels, config.window, config.min_images)
    raise ValueError(f"unknown source '{config.source}'; choose gsv, poses or videos")
