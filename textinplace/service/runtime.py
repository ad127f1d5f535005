"""The maps served: per map its Localizer (made once) and streams; shared by all, the worker pool that
extracts and localises, the single writer that adds and removes images (its thread owns every map's
SQLite connection), one set of networks per model, and the translation of the API's answers into the
service's models."""

from __future__ import annotations

import io
import os
import re
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from fastapi import HTTPException, status
from PIL import Image

from textinplace.api import Extraction, Extractor, Localization, Localizer, floor_label
from textinplace.atomic import write_atomically
from textinplace.config import ServiceConfig
from textinplace.datasets.layout import LayoutError, Pose, format_name, parse_pose
from textinplace.images import ImageLoadError, load_image, resize_long_side
from textinplace.mapstore import DB_FILE, MapError, MapRecord, MapStore, check_building_name
from textinplace.service.metrics import Metrics
from textinplace.service.models import (
    IMAGE_NAME,
    AddedImage,
    AddImageOptions,
    CandidateOut,
    LocalizeAnswer,
    LocalizeOptions,
    MapInfo,
    RemovedImage,
    TextBoxOut,
)
from textinplace.service.pose import map_frame, pose_message
from textinplace.service.streams import Streams
from textinplace.service.uploads import DecodedImage, Upload, decode_upload
from textinplace.service.workers import WorkerPool
from textinplace.stream import Stream
from textinplace.text.spotter import TextBox

ADDED = "added"  # MAP_DIR/added/ holds the images added through the service


def served_maps(paths: Sequence[str | Path]) -> dict[str, Path]:
    """Name -> folder of the maps to serve: the given map folders, or the maps inside one folder that is
    none; a map is named by its building (``textinplace map building``), else by its folder.

    Raises:
        MapError: a folder that holds no map, no maps at all, two maps of one name, an unusable name.
    """
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and not (paths[0] / DB_FILE).is_file() and paths[0].is_dir():
        paths = sorted(p for p in paths[0].iterdir() if (p / DB_FILE).is_file()) or paths
    served: dict[str, Path] = {}
    for path in paths:
        store = MapStore.open(path)  # fails now, with the map's own message, not inside the server
        name = store.building or check_building_name(path.name, f"{path}: a map served without a building name is")
        store.close()
        if name in served:
            raise MapError(f"{served[name]} and {path} are both named {name!r}; name one (`textinplace map building`)")
        served[name] = path
    return served


def images_per_floor(records: Sequence[MapRecord], several: bool) -> dict[str, int]:
    """Images per floor, in floor order: keyed by the floor's number, or ``"BUILDING/FLOOR"`` in a map of
    ``several`` buildings (floor 1 of two buildings is two floors)."""
    counts = Counter((r.pose.building if several else None, r.pose.floor) for r in records)
    return {str(floor_label(name)): n for name, n in sorted(counts.items(), key=lambda c: (c[0][0] or "", c[0][1]))}


class Runtime:
    """One served map, made by :func:`start` in the app's lifespan. Its Localizer is built on the writer's
    thread, which owns the map's SQLite connection; every add and removal goes through that one thread.
    ``frame_id``: the map frame the poses are in (``BUILDING/map``; ``map`` for one map without a building)."""

    def __init__(
        self,
        name: str,
        map_dir: Path,
        localizer: Localizer,
        config: ServiceConfig,
        pools: tuple[WorkerPool, WorkerPool],
        metrics: Metrics,
        frame_id: str,
    ):
        self.name = name
        self.map_dir = map_dir
        self.localizer = localizer
        self.config = config
        self.pool, self.writer = pools
        self.metrics = metrics
        self.frame_id = frame_id
        self.streams: Streams[Stream] = Streams(lambda: Stream(self.localizer), config.max_streams)

    async def localize(self, upload: Upload, options: LocalizeOptions) -> LocalizeAnswer:
        stamp = time.time() if options.timestamp is None else options.timestamp
        return await self.pool.run(self._localize, upload, options, stamp)

    async def add(self, upload: Upload, options: AddImageOptions) -> AddedImage:
        name, pose = requested_pose(options, upload.filename)
        pose = self.placed(pose, options.building)
        image, extraction = await self.pool.run(self._extract, upload)
        record = await self._written(self._write, name, pose, upload, image, extraction)
        return AddedImage(
            key=record.key,
            x=pose.x,
            y=pose.y,
            floor=pose.floor,
            heading=pose.heading,
            texts=[box_out(t) for t in record.texts],
            images=len(self.localizer.records),
        )

    def placed(self, pose: Pose, building: str | None) -> Pose:
        """``pose`` in ``building`` (checked), which a map of several buildings needs.

        Raises:
            HTTPException: 422 for a building name with odd characters, no building in a map of several,
                or another building in a map whose building has no name.
        """
        store = self.localizer.store
        pose = pose if building is None else replace(pose, building=building)
        try:  # what the map would refuse, refused before any work (its refusals are 409s of another cause)
            store.placed([MapRecord("", "", pose, [])], len(store))
        except MapError as error:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT, str(error).removeprefix(f"{store.root}: ")
            ) from error
        return pose

    async def remove(self, key: str) -> RemovedImage:
        return await self._written(self._remove, key)

    async def _written(self, call, *args):
        """``call(*args)`` on the writer thread.

        Raises:
            HTTPException: 409 when another process changed the map since the service opened it (the
                service's map is then refused every write, and the change is not seen until a restart).
        """
        try:
            return await self.writer.run(call, *args)
        except MapError as error:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                "another process changed this map since the service opened it; nothing was written. Restart "
                "the service to serve the map as it is now, and change a served map through the service",
            ) from error

    def map_info(self) -> MapInfo:
        records = self.localizer.records
        rerank = asdict(self.localizer.config)
        del rerank["llm"]  # an endpoint and perhaps a key: not for clients
        return MapInfo(
            name=self.name,
            building=self.localizer.store.building,
            buildings=self.localizer.store.buildings,
            frame_id=self.frame_id,
            fingerprint=self.localizer.store.fingerprint,
            model=asdict(self.localizer.store.model),
            rerank=rerank,
            images=len(records),
            images_per_floor=images_per_floor(records, self.localizer.store.names_per_image),
        )

    def drop_stream(self, stream_id: str) -> bool:
        return self.streams.drop(stream_id)

    def thumbnail(self, key: str) -> tuple[bytes, float]:
        """(JPEG bytes, thumbnail width / image width) of the map image ``key``.

        Raises:
            HTTPException: 404 for a key not in the map or whose image file is gone.
        """
        record = self.localizer.record(key)
        if record is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, "no image with this key in the map")
        try:
            image = load_image(record.path)
        except ImageLoadError as error:
            raise HTTPException(status.HTTP_404_NOT_FOUND, "the map's file for this key cannot be read") from error
        small = resize_long_side(image, min(self.config.thumbnail_side, max(image.shape[:2])))
        buffer = io.BytesIO()
        Image.fromarray(small).save(buffer, format="JPEG", quality=85)
        return buffer.getvalue(), small.shape[1] / image.shape[1]

    def _decode(self, upload: Upload) -> tuple[DecodedImage, float]:
        """The upload's image and the seconds its decoding took."""
        start = time.perf_counter()
        image = decode_upload(upload, self.config.max_pixels)
        return image, time.perf_counter() - start

    def _extract(self, upload: Upload) -> tuple[DecodedImage, Extraction]:
        image, decoded = self._decode(upload)
        extraction = self.localizer.extractor(image.pixels)
        extraction.seconds = {"decode": decoded, **extraction.seconds}
        return image, extraction

    def _localize(self, upload: Upload, options: LocalizeOptions, stamp: float) -> LocalizeAnswer:
        if options.stream is None:
            _, extraction = self._extract(upload)
        else:
            image, decoded = self._decode(upload)  # the stream extracts it: its read policy decides what is read
        if not self.localizer.records:
            raise HTTPException(status.HTTP_409_CONFLICT, "the map is empty; add images with POST /v1/images first")
        name = upload.filename or "<upload>"
        if options.stream is None:
            localization = self.localizer.localize_extraction(name, extraction, options.top, options.rerank())
        else:
            lock, stream = self.streams.get(options.stream)
            with lock:
                pushed = stream.push(image.pixels, options.timestamp, name, options.top, height_m=options.height)
                read = stream.fusion.unread == 0  # whether the read policy read this frame
            if pushed is None:
                raise HTTPException(
                    status.HTTP_422_UNPROCESSABLE_CONTENT,
                    f"timestamp {options.timestamp} is before this stream's last frame; send frames in order "
                    f"or reset the stream (DELETE /v1/streams/{options.stream})",
                )
            localization = pushed
            localization.seconds = {"decode": decoded, **localization.seconds}
            self.metrics.stream_frames.labels("yes" if read else "no").inc()
        self.metrics.observe_stages(localization.seconds)
        return self._answer(localization, options, stamp)

    def _answer(self, localization: Localization, options: LocalizeOptions, stamp: float) -> LocalizeAnswer:
        candidates = localization.candidates
        return LocalizeAnswer(
            query_texts=localization.query_texts,
            text_boxes=[box_out(t) for t in localization.text_boxes],
            building=localization.building,
            floor=localization.floor,
            confidence=localization.confidence,
            floor_posterior={str(f): p for f, p in localization.floor_posterior.items()},
            candidates=[
                CandidateOut(
                    rank=c.rank,
                    vpr_rank=c.vpr_rank,
                    key=c.key,
                    x=c.pose.x,
                    y=c.pose.y,
                    building=c.pose.building,
                    floor=c.pose.floor,
                    heading=c.pose.heading,
                    distance=c.distance,
                    text_score=c.text_score,
                    matched_texts=c.matched_texts,
                    matched_boxes=[box_out(t) for t in self._matched_boxes(c.key, c.matched_texts)],
                )
                for c in candidates
            ],
            pose=pose_message(candidates, localization.floor, stamp, self.config, self.answer_frame(localization)),
            seconds={k: round(v, 5) for k, v in localization.seconds.items()},
            stream=options.stream,
            support=localization.support,
        )

    def answer_frame(self, localization: Localization) -> str:
        """The map frame of an answer: its building's (``BUILDING/map``) in a map of several, else the map's."""
        return map_frame(localization.building) if localization.building else self.frame_id

    def _matched_boxes(self, key: str, matched: list[str]) -> list[TextBox]:
        """The boxes of ``key``'s stored texts that read as one of ``matched`` once normalised."""
        record = self.localizer.record(key)
        if record is None or not matched:
            return []
        normalise = self.localizer.reranker.normalise
        return [t for t in record.texts if set(normalise([t])) & set(matched)]

    def _write(self, name: str, pose: Pose, upload: Upload, image: DecodedImage, extraction: Extraction) -> MapRecord:
        """On the writer thread: the image file, then the map's record (what a 2xx acknowledges)."""
        suffix = image.suffix or ".png"
        key = f"{ADDED}/{format_name(pose, name, suffix)}"
        if key in self.localizer.store:
            raise HTTPException(status.HTTP_409_CONFLICT, f"{key} is already in the map; add it under another name")
        path = self.map_dir / key
        data = upload.data if image.suffix else _png(image.pixels)
        write_atomically(path, lambda tmp: _write_synced(tmp, data))
        try:
            return self.localizer.add_extraction(key, str(path.resolve()), pose, extraction)
        except BaseException:
            path.unlink(missing_ok=True)
            raise

    def _remove(self, key: str) -> RemovedImage:
        """On the writer thread: the map's record (what a 2xx acknowledges), then the image file if the
        service had stored it (under ``MAP_DIR/added/``)."""
        record = self.localizer.record(key)
        if record is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"{key} is not in the map; GET /v1/map lists what is")
        self.localizer.change(
            [key], [], np.zeros((0, self.localizer.store.descriptor_dim), np.float32), f"DELETE {key}"
        )
        if Path(record.path).resolve().is_relative_to((self.map_dir / ADDED).resolve()):
            Path(record.path).unlink(missing_ok=True)
        return RemovedImage(key=key, images=len(self.localizer.records))


async def start(maps: dict[str, Path], config: ServiceConfig, metrics: Metrics) -> dict[str, Runtime]:
    """The runtimes of ``maps`` (name -> folder), their pools and networks shared (one set per model)."""
    pools = WorkerPool("workers", config.workers, config.queue), WorkerPool("writer", 1, config.queue)
    extractors: dict[str, Extractor] = {}

    def open_localizer(map_dir: Path) -> Localizer:
        store = MapStore.open(map_dir)
        fingerprint = store.fingerprint
        store.close()
        localizer = Localizer(map_dir, stream=config.stream, extractor=extractors.get(fingerprint))
        extractors.setdefault(fingerprint, localizer.extractor)
        return localizer

    runtimes = {}
    for name, map_dir in maps.items():
        localizer = await pools[1].run(open_localizer, map_dir)
        named = len(maps) > 1 or localizer.store.building is not None
        runtimes[name] = Runtime(name, map_dir, localizer, config, pools, metrics, map_frame(name if named else None))
    pending = {pool.name: (lambda pool=pool: pool.pending) for pool in pools}
    metrics.watch(lambda: sum(len(r.localizer.records) for r in runtimes.values()), pending)
    return runtimes


async def stop(runtimes: dict[str, Runtime]) -> None:
    pool, writer = next(iter(runtimes.values())).pool, next(iter(runtimes.values())).writer
    pool.shutdown()
    for runtime in runtimes.values():
        await writer.run(runtime.localizer.store.close)
    writer.shutdown()


def requested_pose(options: AddImageOptions, filename: str | None) -> tuple[str, Pose]:
    """(name, pose) of an image to add: the name from ``options.name`` or the uploaded file's name, the pose
    from the fields x, y, floor (heading) or else from a name ``@x@y@floor@heading@name@.jpg``.

    Raises:
        HTTPException: 422 when neither gives a pose, or for a name with other characters than [A-Za-z0-9_.-].
    """
    given = Path(options.name or filename or "").name  # whatever folders a client names are dropped
    pose = None
    if given.startswith("@"):
        parts = Path(given).stem.split("@")
        if len(parts) != 7:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"{given}: name it @x@y@floor@heading@name@.jpg")
        try:
            pose = parse_pose(given)
        except LayoutError as error:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(error)) from error
        name = parts[5]
    else:
        name = Path(given).stem
    if options.x is not None and options.y is not None and options.floor is not None:
        pose = Pose(options.x, options.y, options.floor, options.heading)
    if pose is None:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            "give the pose: x, y and floor (and heading) as parameters, or name=@x@y@floor@heading@name@.jpg",
        )
    if not re.fullmatch(IMAGE_NAME, name):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"image name {name!r}: use 1-80 of the characters A-Z a-z 0-9 _ . - (not starting with '.')",
        )
    return name, pose


def box_out(box: TextBox) -> TextBoxOut:
    return TextBoxOut(text=box.text, score=round(float(box.score), 4), quad=[tuple(p) for p in box.quad])


def _png(pixels) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    return buffer.getvalue()


def _write_synced(path: str, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
