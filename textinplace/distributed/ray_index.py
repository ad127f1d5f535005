"""Indexing on Ray (``pip install textinplace[ray]``): a Ray Data pipeline extracts, the driver writes.

    image entries (driver) -> ray.data.from_items -> map_batches(ExtractActor: one Extractor per actor,
    loads its images by path) -> iter_batches back to the driver -> MapStore.add every FLUSH_EVERY images

The driver is the map's only writer, so the map is written in the same atomic batches as
:func:`textinplace.api.index_images` and an interrupted run resumes where it stopped. On a cluster every
worker must see the images (and any checkpoint file) at the paths the driver names, e.g. on a shared disk.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from textinplace.api import FLUSH_EVERY, Extractor, image_entries
from textinplace.config import IndexConfig, ModelConfig
from textinplace.images import ImageLoadError, load_image
from textinplace.mapstore import DB_FILE, MapRecord, MapStore
from textinplace.text.spotter import TextBox

LOCAL_OBJECT_STORE_BYTES = 512 * 2**20  # a local runtime shares this machine: keep Ray's store small


def import_ray():
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError as error:
        raise ImportError(
            "indexing with --ray needs Ray Data: pip install 'textinplace[ray]' (ray[data]==2.60.0)"
        ) from error
    return ray


class ExtractActor:
    """A Ray actor holding one :class:`~textinplace.api.Extractor`; maps a batch of image paths to
    descriptors (N, D), texts and stage seconds as JSON, and an error message per unreadable image."""

    def __init__(self, model: dict, threads: int):
        os.environ["TEXTINPLACE_THREADS"] = str(threads)
        self.extractor = Extractor(ModelConfig.from_dict(model))

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        descriptors, texts, seconds, errors = [], [], [], []
        for path in batch["path"]:
            try:
                extraction = self.extractor(load_image(path))
            except ImageLoadError as error:
                descriptors.append(np.zeros(self.extractor.descriptor_dim, np.float32))
                texts.append("[]")
                seconds.append("{}")
                errors.append(str(error))
                continue
            descriptors.append(np.asarray(extraction.descriptor, np.float32))
            texts.append(json.dumps([t.to_dict() for t in extraction.texts]))
            seconds.append(json.dumps(extraction.seconds))
            errors.append("")
        return {
            "key": batch["key"],
            "descriptor": np.stack(descriptors),
            "texts": np.array(texts, dtype=object),
            "seconds": np.array(seconds, dtype=object),
            "error": np.array(errors, dtype=object),
        }


def build_map_on_ray(
    images_dir: str | Path,
    map_dir: str | Path,
    model: ModelConfig | None = None,
    address: str | None = None,
    workers: int = 2,
    skip_bad: bool = False,
    index: IndexConfig | None = None,
    threads_per_worker: int = 1,
    batch_size: int = 4,
    progress: bool = True,
    building: str | None = None,
) -> MapStore:
    """:func:`textinplace.api.build_map` with the extraction on Ray: ``workers`` actors of
    ``threads_per_worker`` threads on the cluster at ``address`` (None: a local runtime of ``workers`` CPUs,
    or the runtime this process already joined). Same map, same resume, same refusals.

    Raises:
        ImportError: Ray is not installed.
        ImageLoadError: an unreadable image (unless ``skip_bad``; the map keeps what was done).
    """
    ray = import_ray()
    model = model or ModelConfig()
    entries = {e.key: e for e in image_entries(images_dir, building)}  # the names checked before the map is made
    store = _existing_map(Path(map_dir), model, index)
    todo = [e for e in entries.values() if store is None or e.key not in store]
    if not todo:
        return store or MapStore.create(map_dir, model, Extractor(model).descriptor_dim, index)
    started = not ray.is_initialized()
    if started and address is None:
        ray.init(
            num_cpus=workers, include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES, log_to_driver=False
        )
    elif started:
        ray.init(address=address, log_to_driver=False)
    try:
        context = ray.data.DataContext.get_current()
        context.execution_options.preserve_order = True  # the map's order is the folder's, as without Ray
        context.enable_progress_bars = progress
        dataset = ray.data.from_items([{"path": str(e.path), "key": e.key} for e in todo]).map_batches(
            ExtractActor,
            fn_constructor_kwargs={"model": asdict(model), "threads": threads_per_worker},
            batch_size=batch_size,
            concurrency=workers,
            num_cpus=threads_per_worker,
        )
        for batch in dataset.iter_batches(batch_size=FLUSH_EVERY, batch_format="numpy"):
            keep = []
            for i, error in enumerate(batch["error"]):
                if not error:
                    keep.append(i)
                elif skip_bad:
                    warnings.warn(error, stacklevel=2)
                else:
                    raise ImageLoadError(error)
            if not keep:
                continue
            if store is None:
                store = MapStore.create(map_dir, model, batch["descriptor"].shape[1], index)
                store.first_building(building)
            records = [_record(entries[batch["key"][i]], batch["texts"][i], batch["seconds"][i]) for i in keep]
            store.add(records, batch["descriptor"][keep])
    finally:
        if started:
            ray.shutdown()
    return store or MapStore.create(map_dir, model, Extractor(model).descriptor_dim, index)


def _existing_map(root: Path, model: ModelConfig, index: IndexConfig | None) -> MapStore | None:
    """The map at ``root`` checked against ``model`` and ``index`` (MapError if it differs), or None."""
    if not (root / DB_FILE).is_file():
        return None
    existing = MapStore.open(root)
    dim = existing.descriptor_dim
    existing.close()
    return MapStore.create(root, model, dim, index)


def _record(entry, texts: str, seconds: str) -> MapRecord:
    return MapRecord(
        entry.key,
        str(entry.path.resolve()),
        entry.pose,
        [TextBox.from_dict(t) for t in json.loads(texts)],
        json.loads(seconds),
    )
