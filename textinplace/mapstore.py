"""A persistent map: a faiss index of descriptors beside an SQLite table of poses and texts.

``MAP_DIR/map.sqlite`` holds one row per image (position ``idx`` in the index, the image's key,
path, x, y, floor, heading, texts with boxes and scores, per-stage seconds) and the model's
configuration and fingerprint, and the index settings (:class:`~textinplace.config.IndexConfig`);
the descriptors live in the index type's files (:mod:`textinplace.mapindex`: ``descriptors.faiss`` for
the exact ``flat`` index, memory-mapped ``descriptors.f32`` plus compressed codes for ``ivfpq``/``hnsw``).

Writes go in batches: the descriptors and index are written first (index files to a temporary file
renamed into place), then the rows are committed. Opening a map reconciles the two after an
interruption, so a map on disk is never half written and an interrupted indexing run resumes where it
stopped. Each batch is written under an exclusive lock on ``MAP_DIR/.writer.lock`` and only when the
map on disk is still the one this store opened, so a second process adding to the same map gets a
MapError instead of interleaving its batches with the first one's (where ``fcntl`` exists: Linux, macOS).
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from textinplace.config import IndexConfig, ModelConfig
from textinplace.datasets.layout import Pose
from textinplace.mapindex import MapIndex, build_index, open_index
from textinplace.text.spotter import TextBox

try:
    import fcntl
except ImportError:  # Windows: no advisory locks here, one writer per map is up to the caller
    fcntl = None

FORMAT_VERSION = 1
DB_FILE = "map.sqlite"
LOCK_FILE = ".writer.lock"


class MapError(ValueError):
    """A map folder that cannot be used as asked; the message says why and what to do."""


@dataclass
class MapRecord:
    """One image of the map."""

    key: str
    path: str
    pose: Pose
    texts: list[TextBox]
    seconds: dict[str, float] = field(default_factory=dict)


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS images (
    idx INTEGER PRIMARY KEY, key TEXT UNIQUE NOT NULL, path TEXT NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, floor INTEGER NOT NULL, heading REAL,
    texts TEXT NOT NULL, seconds TEXT NOT NULL
);
"""


class MapStore:
    """Open with :meth:`create` (new or matching map) or :meth:`open` (an existing map as it is)."""

    def __init__(
        self, root: Path, connection: sqlite3.Connection, index: MapIndex, model: ModelConfig, fingerprint: str
    ):
        self.root = root
        self.fingerprint = fingerprint
        self._db = connection
        self.index = index
        self.model = model
        self._keys = {row[0] for row in self._db.execute("SELECT key FROM images")}
        self.descriptor_dim = int(self._db.execute("SELECT value FROM meta WHERE key = 'descriptor_dim'").fetchone()[0])

    @classmethod
    def create(
        cls, root: str | Path, model: ModelConfig, descriptor_dim: int, index: IndexConfig | None = None
    ) -> MapStore:
        """Open the map at ``root`` for ``model``, creating it when absent with ``index`` (default ``flat``).

        Raises:
            MapError: the folder holds a map built with another configuration, or with another index
                than an ``index`` asked for.
        """
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        with _writer_lock(root):  # two processes creating one map: the second opens the first's
            if not (root / DB_FILE).is_file():
                _write_empty_map(root, model, descriptor_dim, index or IndexConfig())
        store = cls.open(root)
        wanted = model.fingerprint()
        if store.fingerprint != wanted:
            store.close()
            raise MapError(
                f"{root}: this map was built with another configuration "
                f"({_describe(store.model, store.fingerprint)}); this run uses {_describe(model, wanted)}. "
                "Use another map folder, or the map's configuration"
            )
        if index is not None and index != store.index.config:
            store.close()
            raise MapError(
                f"{root}: this map has the index {store.index.config.kind} ({store.index.config}); "
                f"asked for {index.kind}. Convert it with `textinplace map convert {root} --index {index.kind}`"
            )
        return store

    @classmethod
    def open(cls, root: str | Path) -> MapStore:
        """Open an existing map, repairing an interrupted last write.

        Raises:
            MapError: no map there, or a map of another format version.
        """
        root = Path(root)
        if not (root / DB_FILE).is_file():
            raise MapError(f"{root}: no map here; build one with `textinplace index IMAGES_DIR {root}`")
        connection = sqlite3.connect(root / DB_FILE)
        meta = dict(connection.execute("SELECT key, value FROM meta"))
        if meta.get("format_version") != str(FORMAT_VERSION):
            connection.close()
            raise MapError(f"{root}: map format {meta.get('format_version')} is not {FORMAT_VERSION}; rebuild it")
        try:
            model = ModelConfig.from_dict(json.loads(meta["model"]))
        except ValueError as error:
            connection.close()
            raise MapError(f"{root}: built by another version of textinplace ({error}); rebuild it") from error
        try:  # maps made before index types have none recorded: flat
            settings = IndexConfig.from_dict(json.loads(meta.get("index", "{}")))
        except (ValueError, TypeError) as error:
            connection.close()
            raise MapError(f"{root}: unreadable index settings ({error}); rebuild the map") from error
        index = open_index(root, settings, int(meta["descriptor_dim"]))
        rows = connection.execute("SELECT COUNT(*) FROM images").fetchone()[0]
        if len(index) != rows:  # an interrupted write, or a writer between its two steps: wait for it
            with _writer_lock(root):
                index = open_index(root, settings, int(meta["descriptor_dim"]))
                rows = connection.execute("SELECT COUNT(*) FROM images").fetchone()[0]
                if len(index) > rows:  # the descriptors were written, the rows never committed
                    index.truncate(rows)
                elif len(index) < rows:
                    connection.execute("DELETE FROM images WHERE idx >= ?", (len(index),))
                    connection.commit()
        return cls(root, connection, index, model, meta["fingerprint"])

    def __len__(self) -> int:
        return len(self.index)

    def __contains__(self, key: str) -> bool:
        return key in self._keys

    def add(self, records: Sequence[MapRecord], descriptors: np.ndarray) -> None:
        """Append records with their (N, D) descriptors, durably, as one step.

        Raises:
            MapError: a key already in the map or twice in ``records`` (checked before anything is written).
        """
        if len(records) != len(descriptors):
            raise ValueError(f"{len(records)} records but {len(descriptors)} descriptors")
        if not records:
            return
        self._check_new_keys([r.key for r in records])
        with self._writing():
            start = len(self.index)
            self.index.add(np.ascontiguousarray(descriptors, dtype=np.float32))
            self._db.executemany(
                "INSERT INTO images VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (
                        start + i,
                        r.key,
                        r.path,
                        r.pose.x,
                        r.pose.y,
                        r.pose.floor,
                        r.pose.heading,
                        json.dumps([t.to_dict() for t in r.texts]),
                        json.dumps(r.seconds),
                    )
                    for i, r in enumerate(records)
                ],
            )
            self._db.commit()
            self._keys.update(r.key for r in records)

    def _check_new_keys(self, keys: Sequence[str]) -> None:
        """Refuse keys already in the map or repeated among ``keys``, naming them."""
        present = sorted(set(keys) & self._keys)
        if present:
            raise MapError(
                f"{self.root}: {_some(present)} already in the map; nothing was added. Give new images other "
                "keys, or remove the old ones first (`textinplace map remove`)"
            )
        seen: set[str] = set()
        repeated = sorted({k for k in keys if k in seen or seen.add(k)})
        if repeated:
            raise MapError(f"{self.root}: {_some(repeated)} twice in this batch; nothing was added. Keep one of each")

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """L2 k-NN: (Q, D) descriptors -> (Q, k') indices and exact squared distances, k' = min(k, size);
        a compressed index finds a short list that is re-ranked exactly."""
        k = min(k, len(self.index))
        if k == 0:
            raise MapError(f"{self.root}: the map is empty; index some images first")
        return self.index.search(np.ascontiguousarray(descriptors, dtype=np.float32), k)

    def records(self, indices: Sequence[int] | None = None) -> list[MapRecord]:
        """Records by index position (all of them, in order, when ``indices`` is None)."""
        if indices is None:
            rows = self._db.execute("SELECT * FROM images ORDER BY idx").fetchall()
            return [_record(row) for row in rows]
        wanted = [int(i) for i in indices]
        marks = ",".join("?" * len(wanted))
        rows = {row[0]: row for row in self._db.execute(f"SELECT * FROM images WHERE idx IN ({marks})", wanted)}
        return [_record(rows[i]) for i in wanted]

    def descriptors(self, rows: Sequence[int] | None = None) -> np.ndarray:
        """The (N, D) stored descriptors of ``rows`` (all of them, in index order, when None)."""
        return self.index.descriptors(None if rows is None else np.asarray(rows, dtype=np.int64))

    def convert(self, index: IndexConfig) -> None:
        """Rebuild the search structure as ``index`` from the stored descriptors (no extraction); the
        new files are written beside the old ones, the switch is one committed row, then the old files go."""
        with self._writing():
            old = self.index
            new = build_index(self.root, index, old.descriptors())
            settings = json.dumps(asdict(index), sort_keys=True)
            self._db.execute("INSERT OR REPLACE INTO meta VALUES ('index', ?)", (settings,))
            self._db.commit()
            kept = {p.resolve() for p in new.files()}
            for path in old.files():
                if path.resolve() not in kept:
                    path.unlink(missing_ok=True)
            self.index = new

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Hold the writer lock, provided the map on disk is still the one this store opened."""
        with _writer_lock(self.root):
            rows = self._db.execute("SELECT COUNT(*) FROM images").fetchone()[0]
            if rows != len(self.index):
                raise MapError(
                    f"{self.root}: another process added to this map since it was opened; one process at a time "
                    "adds to a map: open it again when that one has finished, or index into another folder"
                )
            yield

    def close(self) -> None:
        self._db.close()


def _write_empty_map(root: Path, model: ModelConfig, descriptor_dim: int, index: IndexConfig) -> None:
    """The database (the schema, then the meta rows in one transaction) and an empty index of a new map."""
    meta = {
        "format_version": str(FORMAT_VERSION),
        "fingerprint": model.fingerprint(),
        "model": json.dumps(asdict(model), sort_keys=True),
        "descriptor_dim": str(descriptor_dim),
        "index": json.dumps(asdict(index), sort_keys=True),
    }
    open_index(root, index, descriptor_dim).truncate(0)  # files a removed map may have left
    connection = sqlite3.connect(root / DB_FILE)
    try:
        with connection:
            connection.executescript(_SCHEMA)
            connection.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
    finally:
        connection.close()


@contextmanager
def _writer_lock(root: Path) -> Iterator[None]:
    """An exclusive lock on ``root``'s lock file for a write (waits for another writer's batch)."""
    with open(root / LOCK_FILE, "a") as handle:
        if fcntl is not None:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX)  # released when the file closes
        yield


def indexed_copy(source: MapStore, root: str | Path, index: IndexConfig, chunk: int = 50_000) -> MapStore:
    """The map ``source`` at ``root`` with the index ``index``, brought up to date incrementally: the rows
    it lacks are copied with their stored descriptors (nothing is extracted again). A copy made with
    other query-time settings (nprobe, shortlist...) is converted in place."""
    existing = (Path(root) / DB_FILE).is_file()
    target = MapStore.create(root, source.model, source.descriptor_dim, None if existing else index)
    if target.index.config != index:
        target.convert(index)
    missing = [i for i, record in enumerate(source.records()) if record.key not in target]
    for start in range(0, len(missing), chunk):
        rows = missing[start : start + chunk]
        target.add(source.records(rows), source.descriptors(rows))
    return target


def _some(keys: Sequence[str], shown: int = 5) -> str:
    """The first ``shown`` of ``keys`` for a message, and how many more."""
    more = f" and {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def _record(row: tuple) -> MapRecord:
    idx, key, path, x, y, floor, heading, texts, seconds = row
    return MapRecord(
        key, path, Pose(x, y, floor, heading), [TextBox.from_dict(t) for t in json.loads(texts)], json.loads(seconds)
    )


def _describe(model: ModelConfig, fingerprint: str) -> str:
    return (
        f"backbone={model.backbone}, aggregator={model.aggregator}, checkpoint={model.checkpoint}, "
        f"fingerprint {fingerprint}"
    )
