"""A persistent map: a faiss index of descriptors beside an SQLite table of poses and texts.

``MAP_DIR/map.sqlite`` holds one row per image (position ``idx`` in the index, the image's key,
path, x, y, floor, heading, texts with boxes and scores, per-stage seconds) and the model's
configuration and fingerprint; ``MAP_DIR/descriptors.faiss`` is an exact L2 index (``IndexFlatL2``).

Writes go in batches: the index is written to a temporary file and renamed into place, then the rows
are committed. Opening a map reconciles the two after an interruption, so a map on disk is never
half written and an interrupted indexing run resumes where it stopped.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import faiss
import numpy as np

from textinplace.atomic import write_atomically
from textinplace.config import ModelConfig
from textinplace.datasets.layout import Pose
from textinplace.text.spotter import TextBox

FORMAT_VERSION = 1
INDEX_FILE = "descriptors.faiss"
DB_FILE = "map.sqlite"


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
        self, root: Path, connection: sqlite3.Connection, index: faiss.Index, model: ModelConfig, fingerprint: str
    ):
        self.root = root
        self.fingerprint = fingerprint
        self._db = connection
        self.index = index
        self.model = model
        self._keys = {row[0] for row in self._db.execute("SELECT key FROM images")}

    @classmethod
    def create(cls, root: str | Path, model: ModelConfig, descriptor_dim: int) -> MapStore:
        """Open the map at ``root`` for ``model``, creating it when absent.

        Raises:
            MapError: the folder holds a map built with another configuration.
        """
        root = Path(root)
        if (root / DB_FILE).is_file():
            store = cls.open(root)
            wanted = model.fingerprint()
            if store.fingerprint != wanted:
                store.close()
                raise MapError(
                    f"{root}: this map was built with another configuration "
                    f"({_describe(store.model, store.fingerprint)}); this run uses {_describe(model, wanted)}. "
                    "Use another map folder, or the map's configuration"
                )
            return store
        root.mkdir(parents=True, exist_ok=True)
        connection = sqlite3.connect(root / DB_FILE)
        connection.executescript(_SCHEMA)
        meta = {
            "format_version": str(FORMAT_VERSION),
            "fingerprint": model.fingerprint(),
            "model": json.dumps(asdict(model), sort_keys=True),
            "descriptor_dim": str(descriptor_dim),
        }
        connection.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
        connection.commit()
        index = faiss.IndexFlatL2(descriptor_dim)
        _write_index(index, root / INDEX_FILE)
        return cls(root, connection, index, model, meta["fingerprint"])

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
        dim = int(meta["descriptor_dim"])
        index = faiss.read_index(str(root / INDEX_FILE)) if (root / INDEX_FILE).is_file() else faiss.IndexFlatL2(dim)
        rows = connection.execute("SELECT COUNT(*) FROM images").fetchone()[0]
        if index.ntotal > rows:  # the index was written, the rows never committed
            index.remove_ids(np.arange(rows, index.ntotal, dtype=np.int64))
            _write_index(index, root / INDEX_FILE)
        elif index.ntotal < rows:
            connection.execute("DELETE FROM images WHERE idx >= ?", (index.ntotal,))
            connection.commit()
        return cls(root, connection, index, model, meta["fingerprint"])

    def __len__(self) -> int:
        return self.index.ntotal

    def __contains__(self, key: str) -> bool:
        return key in self._keys

    def add(self, records: Sequence[MapRecord], descriptors: np.ndarray) -> None:
        """Append records with their (N, D) descriptors, durably, as one step."""
        if len(records) != len(descriptors):
            raise ValueError(f"{len(records)} records but {len(descriptors)} descriptors")
        if not records:
            return
        start = self.index.ntotal
        self.index.add(np.ascontiguousarray(descriptors, dtype=np.float32))
        _write_index(self.index, self.root / INDEX_FILE)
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

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact L2 k-NN: (Q, D) descriptors -> (Q, k') indices and squared distances, k' = min(k, size)."""
        k = min(k, self.index.ntotal)
        if k == 0:
            raise MapError(f"{self.root}: the map is empty; index some images first")
        distances, indices = self.index.search(np.ascontiguousarray(descriptors, dtype=np.float32), k)
        return indices, distances

    def records(self, indices: Sequence[int] | None = None) -> list[MapRecord]:
        """Records by index position (all of them, in order, when ``indices`` is None)."""
        if indices is None:
            rows = self._db.execute("SELECT * FROM images ORDER BY idx").fetchall()
            return [_record(row) for row in rows]
        wanted = [int(i) for i in indices]
        marks = ",".join("?" * len(wanted))
        rows = {row[0]: row for row in self._db.execute(f"SELECT * FROM images WHERE idx IN ({marks})", wanted)}
        return [_record(rows[i]) for i in wanted]

    def descriptors(self) -> np.ndarray:
        """All (N, D) stored descriptors, in index order."""
        return self.index.reconstruct_n(0, self.index.ntotal) if self.index.ntotal else np.zeros((0, self.index.d))

    def close(self) -> None:
        self._db.close()


def _record(row: tuple) -> MapRecord:
    idx, key, path, x, y, floor, heading, texts, seconds = row
    return MapRecord(
        key, path, Pose(x, y, floor, heading), [TextBox.from_dict(t) for t in json.loads(texts)], json.loads(seconds)
    )


def _write_index(index: faiss.Index, path: Path) -> None:
    write_atomically(path, lambda tmp: faiss.write_index(index, tmp))


def _describe(model: ModelConfig, fingerprint: str) -> str:
    return (
        f"backbone={model.backbone}, aggregator={model.aggregator}, checkpoint={model.checkpoint}, "
        f"fingerprint {fingerprint}"
    )
