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

Removing is one committed transaction: the rows go, their descriptors stay in the index as skipped
positions (``meta.positions`` counts the positions ever committed) until a compaction writes the live
descriptors as the index's next generation and commits it with the renumbered rows (the old files are
deleted after, or by the next writer). Callers see the live images only, as rows 0..N-1 in the order
they were added (:meth:`MapStore.search` and :meth:`MapStore.records` speak in those rows). Every
change is a row of the ``log`` table in the same transaction (:meth:`MapStore.log`).

Buildings: a map of one building keeps its name in the meta row (``map building``) and none per image;
a map of several (a merge of named buildings' maps) names each image's building in its row (the
``building`` column, added when first needed) and its poses say it (:attr:`Pose.building`).

A compaction builds the next generation outside ``guard`` (a reader's lock: searches go on over the
current one) and only switches over under it.
"""

from __future__ import annotations

import datetime
import fnmatch
import json
import re
import shlex
import shutil
import sqlite3
import sys
from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from textinplace.config import IndexConfig, ModelConfig
from textinplace.datasets.layout import Pose
from textinplace.mapindex import MapIndex, build_index, is_index_file, open_index
from textinplace.text.spotter import TextBox

try:
    import fcntl
except ImportError:  # Windows: no advisory locks here, one writer per map is up to the caller
    fcntl = None

FORMAT_VERSION = 1
DB_FILE = "map.sqlite"
LOCK_FILE = ".writer.lock"
COMPACT_SHARE = 0.2  # removed positions beyond this share of the index: compacted after the change
BUILDING_NAME = r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}"
WHERE_FIELDS = ("floor", "key", "building")
COLUMNS = ("idx", "key", "path", "x", "y", "floor", "heading", "texts", "seconds")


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
CREATE TABLE IF NOT EXISTS log (
    id INTEGER PRIMARY KEY, time TEXT NOT NULL, command TEXT NOT NULL, action TEXT NOT NULL, keys TEXT NOT NULL
);
"""


@dataclass(frozen=True)
class Change:
    """One row of a map's change log: ``action`` (added, removed, compacted, converted, building) of
    ``keys`` at ``time`` (UTC, ISO 8601) by ``command``."""

    id: int
    time: str
    command: str
    action: str
    keys: list[str]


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
        self.descriptor_dim = int(self._meta("descriptor_dim"))
        self._load_state()

    def _meta(self, key: str, default: str | None = None) -> str | None:
        row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else row[0]

    def _load_state(self) -> None:
        """The committed state: keys, live positions (N,) ascending, positions ever committed, log version,
        the building this map is of (its map frame is ``BUILDING/map``; None when not named or when the
        map holds several) and the buildings its images name (empty for a map of one)."""
        rows = self._db.execute("SELECT idx, key FROM images ORDER BY idx").fetchall()
        self._keys = {key for _, key in rows}
        self._live = np.array([idx for idx, _ in rows], dtype=np.int64)
        self._positions = _positions(self._db)
        self._version = _version(self._db)
        self.generation = int(self._meta("generation", "0"))
        self.building = self._meta("building")
        self._building_column = any(row[1] == "building" for row in self._db.execute("PRAGMA table_info(images)"))
        self._named = self._building_column and bool(
            self._db.execute("SELECT 1 FROM images WHERE building IS NOT NULL LIMIT 1").fetchone()
        )
        self._read_buildings()
        self.index.set_removed(np.setdiff1d(np.arange(self._positions), self._live))

    @property
    def names_per_image(self) -> bool:
        """Whether each image names its building (a map of several buildings) rather than the map."""
        return self._named

    @property
    def buildings(self) -> list[str]:
        """The buildings this map's images are of: several for a map of several, the map's building (or
        none, unnamed) for a map of one (read by any thread: kept, not queried)."""
        if not self._named:
            return [] if self.building is None else [self.building]
        return self._buildings

    def _read_buildings(self) -> None:
        self._buildings = (
            [b for (b,) in self._db.execute("SELECT DISTINCT building FROM images ORDER BY building")]
            if self._named
            else []
        )

    def key_buildings(self) -> dict[str, str | None]:
        """Key -> the building of that image (the map's for a map of one)."""
        if not self._named:
            return dict.fromkeys(self._keys, self.building)
        return dict(self._db.execute("SELECT key, building FROM images"))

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
        dim = int(meta["descriptor_dim"])
        if not connection.execute("SELECT 1 FROM sqlite_master WHERE name = 'log'").fetchone():
            with connection:  # a map made before the change log gets an empty one
                connection.executescript(_SCHEMA)
        index = open_index(root, settings, dim, int(meta.get("generation", "0")))
        if len(index) != _positions(connection):  # an interrupted write, or a writer between its steps
            with _writer_lock(root):  # wait for it, then read what it committed
                generation = connection.execute("SELECT value FROM meta WHERE key = 'generation'").fetchone()
                index = open_index(root, settings, dim, int(generation[0]) if generation else 0)
                positions = _positions(connection)
                if len(index) > positions:  # the descriptors were written, the rows never committed
                    index.truncate(positions)
                elif len(index) < positions:
                    with connection:
                        connection.execute("DELETE FROM images WHERE idx >= ?", (len(index),))
                        _set_meta(connection, "positions", len(index))
        return cls(root, connection, index, model, meta["fingerprint"])

    def __len__(self) -> int:
        """Images in the map (removed ones not counted)."""
        return len(self._live)

    def __contains__(self, key: str) -> bool:
        return key in self._keys

    def add(self, records: Sequence[MapRecord], descriptors: np.ndarray, command: str | None = None) -> None:
        """Append records with their (N, D) descriptors, durably, as one step (``command``: what the
        log records; default this process's command line).

        Raises:
            MapError: a key already in the map or twice in ``records`` (checked before anything is written).
        """
        self.change((), records, descriptors, command)

    def remove(
        self, keys: Iterable[str], command: str | None = None, guard: AbstractContextManager | None = None
    ) -> None:
        """Remove the images ``keys`` durably, as one step; compacts the index when removed positions
        pass ``COMPACT_SHARE`` of it (``guard``: as for :meth:`change`).

        Raises:
            MapError: a key that is not in the map (nothing is removed).
        """
        self.change(keys, (), np.zeros((0, self.descriptor_dim), np.float32), command, guard)

    def change(
        self,
        remove: Iterable[str],
        records: Sequence[MapRecord],
        descriptors: np.ndarray,
        command: str | None = None,
        guard: AbstractContextManager | None = None,
        committed: Callable[[], None] | None = None,
    ) -> None:
        """Remove the images ``remove`` and add ``records`` with their (N, D) ``descriptors`` in one
        transaction: a reader, or a map opened after a crash, has all of it or none of it.

        ``guard``: held (e.g. a reader's lock) while the index grows and the change is committed and
        shown, then ``committed()`` is called under it; a compaction the change makes due builds the next
        generation without it and holds it only to switch over.

        Raises:
            MapError: a key to remove that is not in the map, a key to add that stays in the map or is
                twice in ``records``, an image without a building in a map of several, a building name
                with odd characters, an image of another building in a map whose building has no name;
                nothing is changed.
        """
        gone = sorted(set(remove))
        if len(records) != len(descriptors):
            raise ValueError(f"{len(records)} records but {len(descriptors)} descriptors")
        if not gone and not records:
            return
        self.check_change(gone, [r.key for r in records])
        records, named = self.placed(records, len(self) - len(gone))
        command = command or this_command()
        guard = guard or nullcontext()
        with self._writing():
            start = self._positions
            gone_positions = [
                self._db.execute("SELECT idx FROM images WHERE key = ?", (k,)).fetchone()[0] for k in gone
            ]
            with guard:
                if records:
                    self.index.add(np.ascontiguousarray(descriptors, dtype=np.float32))
                try:
                    if named and not self._building_column:  # the first map of several buildings
                        self._db.execute("ALTER TABLE images ADD COLUMN building TEXT")
                    with self._db:
                        self._db.executemany("DELETE FROM images WHERE key = ?", [(k,) for k in gone])
                        if named and not self._named:  # becomes a map of several: each row names its own
                            self._db.execute("UPDATE images SET building = ? WHERE building IS NULL", (self.building,))
                            self._db.execute("DELETE FROM meta WHERE key = 'building'")
                            self._log("building", sorted({r.pose.building for r in records}), command)
                        columns = COLUMNS + (("building",) if named else ())
                        self._db.executemany(
                            f"INSERT INTO images ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})",
                            [_row(start + i, r, named) for i, r in enumerate(records)],
                        )
                        _set_meta(self._db, "positions", start + len(records))
                        self._log("removed", gone, command)
                        self._log("added", [r.key for r in records], command)
                except BaseException:  # rolled back: so are the descriptors
                    self.index.truncate(start)
                    raise
                self._keys.difference_update(gone)
                self._keys.update(r.key for r in records)
                live = np.setdiff1d(self._live, gone_positions, assume_unique=True)
                self._live = np.concatenate([live, np.arange(start, start + len(records), dtype=np.int64)])
                self._positions, self._version = start + len(records), _version(self._db)
                self.index.set_removed(np.concatenate([self.index.removed, gone_positions]).astype(np.int64))
                self._building_column |= named
                if named and not self._named:
                    self._named, self.building = True, None
                if named:
                    self._read_buildings()
                if committed is not None:
                    committed()
            if len(self.index.removed) > COMPACT_SHARE * len(self.index):
                self._compact(command, guard)

    def placed(self, records: Sequence[MapRecord], staying: int) -> tuple[list[MapRecord], bool]:
        """(``records`` with the building each row gets, whether the rows name their buildings).

        A map of one building keeps its name in the meta row: an image of it names none. An image of
        another building makes a map of several, where every row names its own (the rows there were get
        the map's building). ``staying``: images of the map that stay.

        Raises:
            MapError: as :meth:`change`.
        """
        others = sorted({r.pose.building for r in records} - {None, self.building})
        for building in others:
            check_building_name(building, f"{self.root}: an image's building")
        if not self._named and not others:  # one building, as before
            return [r if r.pose.building is None else in_building(r, None) for r in records], False
        if not self._named and staying and self.building is None:
            raise MapError(
                f"{self.root}: this map's building has no name, and images of {', '.join(others)} would join it; "
                f"nothing was changed. Name it first (`textinplace map building {self.root} NAME`)"
            )
        default = None if self._named else self.building
        unnamed = [r.key for r in records if r.pose.building is None and default is None]
        if unnamed:
            raise MapError(
                f"{self.root}: this map holds several buildings ({', '.join(self.buildings) or 'none yet'}); "
                f"{some_keys(unnamed)} name no building; nothing was changed. Give each image its building"
            )
        return [r if r.pose.building else in_building(r, default) for r in records], True

    def check_change(self, gone: Collection[str], added: Sequence[str]) -> None:
        """Refuse keys to remove that are not in the map, and added keys that stay in it or repeat, naming them.

        Raises:
            MapError: as :meth:`change`.
        """
        missing = sorted(set(gone) - self._keys)
        if missing:
            raise MapError(
                f"{self.root}: {some_keys(missing)} not in the map; nothing was changed. "
                f"See the keys with `textinplace map log {self.root}`"
            )
        leaving = set(gone)
        present = sorted(k for k in set(added) if k in self._keys and k not in leaving)
        if present:
            raise MapError(
                f"{self.root}: {some_keys(present)} already in the map; nothing was added. Give new images other "
                "keys, or remove the old ones first (`textinplace map remove`)"
            )
        seen: set[str] = set()
        repeated = sorted({k for k in added if k in seen or seen.add(k)})
        if repeated:
            raise MapError(
                f"{self.root}: {some_keys(repeated)} twice in this batch; nothing was added. Keep one of each"
            )

    def compact(self, command: str | None = None, guard: AbstractContextManager | None = None) -> None:
        """Drop the removed images' descriptors from the index (rows, searches and answers are unchanged).

        ``guard``: a reader's lock, held only to switch over (searches go on while the next generation is built)."""
        with self._writing():
            self._compact(command or this_command(), guard or nullcontext())

    def _compact(self, command: str, guard: AbstractContextManager) -> None:
        """Under the writer lock: the live descriptors as the next generation's files (searches of this
        store go on over the current one meanwhile), one transaction that renumbers the rows 0..N-1 and
        commits it (a crash before leaves the current one, after it the next), the switch of what
        :meth:`search` reads under ``guard``, then the old files go."""
        if not len(self.index.removed):
            return
        generation = self.generation + 1
        new = self.index.compacted(self._live, generation)
        with self._db:  # ascending: each row moves down onto a position no other row holds any more
            self._db.executemany(
                "UPDATE images SET idx = ? WHERE idx = ?", [(i, int(p)) for i, p in enumerate(self._live)]
            )
            _set_meta(self._db, "positions", len(self._live))
            _set_meta(self._db, "generation", generation)
            self._log("compacted", [], command)
        with guard:  # a search reads the index, the live rows and the positions together
            self.index, self.generation = new, generation
            self._live = np.arange(len(self._live), dtype=np.int64)
            self._positions, self._version = len(self._live), _version(self._db)
        _remove_other_index_files(self.root, new)

    def _log(self, action: str, keys: Sequence[str], command: str) -> None:
        """A change-log row (inside the caller's transaction); none for an empty add or removal."""
        if keys or action not in ("added", "removed"):
            now = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
            self._db.execute(
                "INSERT INTO log (time, command, action, keys) VALUES (?, ?, ?, ?)",
                (now, command, action, json.dumps(list(keys))),
            )

    def log(self) -> list[Change]:
        """Every change to this map, oldest first."""
        rows = self._db.execute("SELECT id, time, command, action, keys FROM log ORDER BY id").fetchall()
        return [Change(i, t, c, a, json.loads(k)) for i, t, c, a, k in rows]

    def first_building(self, name: str | None) -> None:
        """An empty map without a building takes ``name`` as its own, so that a first run indexed with a
        building makes a map of that one building (None, or a map with images or a name: nothing)."""
        if name is not None and not len(self) and self.building is None and not self._named:
            self.set_building(name)

    def set_building(self, name: str, command: str | None = None) -> None:
        """Name the building this map is of.

        Raises:
            MapError: a name other than 1-64 of A-Z a-z 0-9 _ - (starting with a letter or digit); a map
                of several buildings (each image names its own).
        """
        check_building_name(name, f"{self.root}: building")
        if self._named:
            raise MapError(
                f"{self.root}: this map holds several buildings ({', '.join(self.buildings)}), each image names "
                "its own; nothing was changed"
            )
        with self._writing(), self._db:
            _set_meta(self._db, "building", name)
            self._log("building", [name], command or this_command())
        self._version, self.building = _version(self._db), name

    def select(
        self, where: str | None = None, older_than: datetime.datetime | None = None, area: Area | None = None
    ) -> list[str]:
        """The keys matching every condition: ``where`` ``FIELD=VALUE[,VALUE...]`` joined by ``and``
        (fields: ``floor``, an integer; ``key``, a glob; ``building``, a name), added before ``older_than`` (by the log;
        images added before the map had one count as older than any date), taken inside ``area``.

        Raises:
            MapError: a condition that cannot be read.
        """
        records = self.records()
        keep = [inside(r.pose, area) for r in records]
        for field_name, values in _conditions(where, self.root):
            for i, r in enumerate(records):
                if field_name == "floor":
                    keep[i] &= r.pose.floor in {int(v) for v in values}
                elif field_name == "building":
                    keep[i] &= (r.pose.building or self.building) in values
                else:
                    keep[i] &= any(fnmatch.fnmatchcase(r.key, v) for v in values)
        if older_than is not None:
            added: dict[str, str] = {}
            for change in self.log():
                if change.action == "added":
                    added.update(dict.fromkeys(change.keys, change.time))
            limit = older_than if older_than.tzinfo else older_than.replace(tzinfo=datetime.UTC)
            for i, r in enumerate(records):
                keep[i] &= r.key not in added or datetime.datetime.fromisoformat(added[r.key]) < limit
        return [r.key for r, kept in zip(records, keep) if kept]

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """L2 k-NN: (Q, D) descriptors -> (Q, k') rows and exact squared distances, k' = min(k, size);
        a compressed index finds a short list that is re-ranked exactly."""
        k = min(k, len(self))
        if k == 0:
            raise MapError(f"{self.root}: the map is empty; index some images first")
        positions, distances = self.index.search(np.ascontiguousarray(descriptors, dtype=np.float32), k)
        if self._positions == len(self._live):  # nothing removed: positions are rows
            return positions, distances
        rows = np.searchsorted(self._live, positions)
        return np.where(positions >= 0, rows, -1), distances

    def records(self, indices: Sequence[int] | None = None) -> list[MapRecord]:
        """Records by row (all of them, in order, when ``indices`` is None)."""
        if indices is None:
            rows = self._db.execute("SELECT * FROM images ORDER BY idx").fetchall()
            return [_record(row) for row in rows]
        wanted = [int(self._live[int(i)]) for i in indices]
        marks = ",".join("?" * len(wanted))
        rows = {row[0]: row for row in self._db.execute(f"SELECT * FROM images WHERE idx IN ({marks})", wanted)}
        return [_record(rows[i]) for i in wanted]

    def descriptors(self, rows: Sequence[int] | None = None) -> np.ndarray:
        """The (N, D) stored descriptors of ``rows`` (all of them, in row order, when None)."""
        if rows is None:
            return self.index.descriptors(None if self._positions == len(self._live) else self._live)
        return self.index.descriptors(self._live[np.asarray(rows, dtype=np.int64)])

    def convert(self, index: IndexConfig) -> None:
        """Rebuild the search structure as ``index`` from the stored descriptors (no extraction); the
        new files are written beside the old ones, the switch is one committed row, then the old files go."""
        command = this_command()
        with self._writing():
            self._compact(command, nullcontext())
            new = build_index(self.root, index, self.index.descriptors(), self.generation)
            with self._db:
                _set_meta(self._db, "index", json.dumps(asdict(index), sort_keys=True))
                self._log("converted", [], command)
            self.index = new
            _remove_other_index_files(self.root, new)
            self._load_state()

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Hold the writer lock, provided the map on disk is still the one this store opened (files an
        interrupted write left, of no committed index, are deleted first)."""
        with _writer_lock(self.root):
            if _version(self._db) != self._version or _positions(self._db) != self._positions:
                raise MapError(
                    f"{self.root}: another process changed this map since it was opened; one process at a time "
                    "changes a map: open it again when that one has finished, or index into another folder"
                )
            _remove_other_index_files(self.root, self.index)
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
    _copy_rows(source, target, [i for i, record in enumerate(source.records()) if record.key not in target], chunk)
    return target


def _copy_rows(
    source: MapStore,
    target: MapStore,
    rows: Sequence[int],
    chunk: int,
    command: str | None = None,
    placed: Callable[[MapRecord], MapRecord] | None = None,
):
    """Add ``source``'s ``rows`` to ``target`` with their stored descriptors, ``chunk`` at a time
    (each record through ``placed`` first, when given)."""
    for start in range(0, len(rows), chunk):
        part = rows[start : start + chunk]
        records = source.records(part)
        target.add([placed(r) for r in records] if placed else records, source.descriptors(part), command)


def merge_maps(sources: Sequence[str | Path], out: str | Path, chunk: int = 50_000) -> MapStore:
    """A new map at ``out`` holding every image of ``sources`` (maps of one model), with their stored
    descriptors and the first source's index type; written in ``.OUT.merging`` beside it and renamed into
    place when whole.

    Maps of one building make a map of that building. Maps of several named buildings make a map of
    several: each image keeps its building, and a key that images of two buildings share becomes
    ``BUILDING/KEY`` for each of them.

    Raises:
        MapError: ``out`` exists; a source of another configuration (as :meth:`MapStore.create`); an
            unnamed source beside a named one; a key in two sources of one building. Nothing is written then.
    """
    out = Path(out)
    if out.exists():
        raise MapError(f"{out}: already exists; merge into a new folder")
    stores = [MapStore.open(s) for s in sources]
    try:
        first = stores[0]
        for store in stores[1:]:
            if store.fingerprint != first.fingerprint:
                raise MapError(
                    f"{store.root}: this map was built with another configuration "
                    f"({_describe(store.model, store.fingerprint)}) than {first.root} "
                    f"({_describe(first.model, first.fingerprint)}); only maps of one configuration merge"
                )
        buildings = sorted({b for store in stores for b in store.buildings})
        unnamed = [store for store in stores if not store.buildings]
        if buildings and unnamed:
            named = next(store for store in stores if store.buildings)
            raise MapError(
                f"{unnamed[0].root} has no building name and {named.root} is of building "
                f"{', '.join(named.buildings)}: name it (`textinplace map building {unnamed[0].root} NAME`) to merge "
                "them into a map of several buildings, or serve the maps side by side (`textinplace serve MAP_A MAP_B`)"
            )
        several = len(buildings) > 1
        of = [store.key_buildings() for store in stores]
        owners: dict[str, set] = {}
        for keys in of:
            for key, building in keys.items():
                owners.setdefault(key, set()).add(building)
        shared = {key for key, names in owners.items() if len(names) > 1}  # by images of two buildings
        renamed = [{k: f"{b}/{k}" if k in shared else k for k, b in keys.items()} for keys in of]
        seen: dict[str, Path] = {}
        for store, names in zip(stores, renamed):
            twice = sorted(k for k in names.values() if k in seen)
            if twice:
                raise MapError(
                    f"{some_keys(twice)} in both {seen[twice[0]]} and {store.root}; nothing was merged. "
                    f"Remove one of each first (`textinplace map remove {store.root} KEY...`)"
                )
            seen.update(dict.fromkeys(names.values(), store.root))
        scratch = out.parent / f".{out.name}.merging"
        shutil.rmtree(scratch, ignore_errors=True)  # what an interrupted merge left
        target = MapStore.create(scratch, first.model, first.descriptor_dim, first.index.config)
        if buildings and not several:
            target.set_building(buildings[0])
        for store, keys, names in zip(stores, of, renamed):

            def placed(record: MapRecord, keys=keys, names=names) -> MapRecord:
                building = keys[record.key] if several else None
                return replace(in_building(record, building), key=names[record.key])

            command = f"textinplace map merge: from {store.root}"
            _copy_rows(store, target, range(len(store)), chunk, command, placed)
        target.close()
        scratch.rename(out)
    finally:
        for store in stores:
            store.close()
    return MapStore.open(out)


Area = tuple[float, float, float, float]  # (x0, y0, x1, y1) metres, bounds included


def inside(pose: Pose, area: Area | None) -> bool:
    """Whether ``pose`` lies in ``area`` (always, for None)."""
    return area is None or (area[0] <= pose.x <= area[2] and area[1] <= pose.y <= area[3])


def this_command() -> str:
    """This process's command line, as the change log records it by default."""
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


def check_building_name(name: str, what: str = "building") -> str:
    """``name`` when it is a usable building name (1-64 of A-Z a-z 0-9 _ -, starting with a letter or digit).

    Raises:
        MapError: another name.
    """
    if not re.fullmatch(BUILDING_NAME, name):
        raise MapError(f"{what} {name!r}: use 1-64 of A-Z a-z 0-9 _ - (starting with a letter or a digit)")
    return name


def _conditions(where: str | None, root: Path) -> list[tuple[str, list[str]]]:
    """``FIELD=VALUE[,VALUE]`` conditions joined by ``and`` -> [(field, values)].

    Raises:
        MapError: an unknown field, no ``=``, or a floor that is not an integer.
    """
    conditions = []
    for part in re.split(r"\s+and\s+", where.strip()) if where and where.strip() else []:
        field_name, equals, value = part.partition("=")
        field_name, values = field_name.strip(), [v.strip() for v in value.split(",") if v.strip()]
        if not equals or field_name not in WHERE_FIELDS or not values:
            raise MapError(
                f"{root}: --where {part!r}: expected FIELD=VALUE[,VALUE...] with FIELD one of "
                f'{", ".join(WHERE_FIELDS)} (e.g. "floor=3" or "key=corridor/*"), joined by \'and\''
            )
        if field_name == "floor" and not all(re.fullmatch(r"-?\d+", v) for v in values):
            raise MapError(f"{root}: --where {part!r}: a floor is an integer")
        conditions.append((field_name, values))
    return conditions


def _positions(connection: sqlite3.Connection) -> int:
    """Index positions ever committed (maps from before removal have none recorded: their row count)."""
    row = connection.execute("SELECT value FROM meta WHERE key = 'positions'").fetchone()
    return int(row[0]) if row else connection.execute("SELECT COUNT(*) FROM images").fetchone()[0]


def _version(connection: sqlite3.Connection) -> int:
    """The last change-log row: what a writer compares to see whether another process changed the map."""
    return connection.execute("SELECT COALESCE(MAX(id), 0) FROM log").fetchone()[0]


def _set_meta(connection: sqlite3.Connection, key: str, value: object) -> None:
    connection.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, str(value)))


def _remove_other_index_files(root: Path, index: MapIndex) -> None:
    """Delete the index files in ``root`` that ``index`` does not use (an older generation or kind, or
    an interrupted write's temporary); called under the writer lock."""
    kept = {p.resolve() for p in index.files()}
    for path in root.iterdir():
        if is_index_file(path) and path.resolve() not in kept:
            path.unlink(missing_ok=True)


def in_building(record: MapRecord, building: str | None) -> MapRecord:
    return replace(record, pose=replace(record.pose, building=building))


def _row(idx: int, r: MapRecord, named: bool = False) -> tuple:
    """The values of ``COLUMNS`` (and ``building`` when ``named``) of record ``r`` at position ``idx``."""
    return (
        idx,
        r.key,
        r.path,
        r.pose.x,
        r.pose.y,
        r.pose.floor,
        r.pose.heading,
        json.dumps([t.to_dict() for t in r.texts]),
        json.dumps(r.seconds),
    ) + ((r.pose.building,) if named else ())


def some_keys(keys: Sequence[str], shown: int = 5) -> str:
    """The first ``shown`` of ``keys`` for a message, and how many more."""
    more = f" and {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more


def _record(row: tuple) -> MapRecord:
    idx, key, path, x, y, floor, heading, texts, seconds = row[:9]
    building = row[9] if len(row) > 9 else None
    return MapRecord(
        key,
        path,
        Pose(x, y, floor, heading, building),
        [TextBox.from_dict(t) for t in json.loads(texts)],
        json.loads(seconds),
    )


def _describe(model: ModelConfig, fingerprint: str) -> str:
    return (
        f"backbone={model.backbone}, aggregator={model.aggregator}, checkpoint={model.checkpoint}, "
        f"fingerprint {fingerprint}"
    )
