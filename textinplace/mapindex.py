"""A map's index types behind one small interface (:class:`MapIndex`): how the nearest descriptors are found.

``flat``
    ``IndexFlatL2`` in ``descriptors.faiss``: every descriptor held in memory and searched exactly
    (the layout of the first maps, which open unchanged).
``ivfpq`` / ``hnsw``
    faiss ``index_factory`` strings ``OPQ{m}_{d},IVF{nlist},PQ{m}`` and ``OPQ{m}_{d},HNSW{M}_PQ{m}``
    (m bytes of code per image) in ``index-{label}.faiss``, trained from the map's own descriptors once
    ``min_train`` exist, then added to incrementally. The full float32 descriptors stay on disk in
    ``descriptors.f32`` (rows of D floats, appended, memory-mapped); the short list the codes find is
    re-ranked exactly from them, so the top-K is as good as exact whenever the true neighbours are in it.
    Below ``min_train`` descriptors the map is searched exactly over that file, with a warning.

Crash safety: :meth:`MapIndex.add` writes the descriptors, then the index file (atomically, by
rename); the caller commits its rows last and, on opening, :meth:`MapIndex.truncate` drops whatever
an interrupted write left beyond the committed rows.

Removal: a removed row keeps its position and is skipped by every search (:meth:`MapIndex.set_removed`,
a faiss ID selector, so a compressed index's short list holds live rows only); :meth:`MapIndex.compacted`
writes the live rows as the files of the next *generation* (``descriptors.g2.faiss``, ...), beside
the current ones, so the caller switches over by committing the generation and then deletes the old files.
"""

from __future__ import annotations

import hashlib
import math
import os
import warnings
from dataclasses import replace
from pathlib import Path

import faiss
import numpy as np

from textinplace.atomic import write_atomically
from textinplace.config import IndexConfig

FLAT_FILE = "descriptors.faiss"
RAW_FILE = "descriptors.f32"
ADD_CHUNK = 65_536  # descriptors added to a faiss index per call while (re)building


class MapIndex:
    """The nearest-neighbour structure of one map folder: ``len`` positions, of which those given to
    :meth:`set_removed` are never returned."""

    config: IndexConfig
    removed: np.ndarray = np.zeros(0, np.int64)
    _selector: faiss.IDSelector | None = None

    def __len__(self) -> int:
        raise NotImplementedError

    def set_removed(self, positions: np.ndarray) -> None:
        """Skip the (R,) positions ``positions`` in every later search."""
        self.removed = np.unique(np.asarray(positions, dtype=np.int64))
        self._selector = faiss.IDSelectorNot(faiss.IDSelectorBatch(self.removed)) if len(self.removed) else None

    @property
    def live(self) -> int:
        """Positions a search may return."""
        return len(self) - len(self.removed)

    def compacted(self, keep: np.ndarray, generation: int) -> MapIndex:
        """A new index of the (N,) positions ``keep`` (ascending) as rows 0..N-1, its files those of
        ``generation`` (written atomically; this index's files are left as they are)."""
        raise NotImplementedError

    def add(self, descriptors: np.ndarray) -> None:
        """Append (N, D) float32 descriptors, written to disk before returning."""
        raise NotImplementedError

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) -> (Q, k) positions and exact squared L2 distances, nearest first, removed positions
        skipped (k <= :attr:`live`)."""
        raise NotImplementedError

    def descriptors(self, rows: np.ndarray | None = None) -> np.ndarray:
        """The stored (N, D) descriptors of ``rows`` (all of them, in order, when None)."""
        raise NotImplementedError

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` descriptors (repair after an interrupted write)."""
        raise NotImplementedError

    def files(self) -> list[Path]:
        """The files this index lives in."""
        raise NotImplementedError


def open_index(root: Path, config: IndexConfig, dim: int, generation: int = 0) -> MapIndex:
    """The index of kind ``config.kind`` stored in ``root`` as ``generation`` (empty when its files are absent)."""
    if config.kind == "flat":
        return FlatIndex(root, dim, generation)
    return CompressedIndex(root, config, dim, generation)


def generation_file(root: Path, name: str, generation: int) -> Path:
    """``root/name`` for generation 0 (the first maps' names), ``root/STEM.gN.SUFFIX`` after."""
    if generation == 0:
        return root / name
    stem, _, suffix = name.rpartition(".")
    return root / f"{stem}.g{generation}.{suffix}"


def is_index_file(path: Path) -> bool:
    """Whether ``path`` is a file some index (of any kind or generation), or its unfinished temporary, writes."""
    name = path.name.lstrip(".")
    return name.startswith(("descriptors.", "index-")) and path.is_file()


def build_index(root: Path, config: IndexConfig, descriptors: np.ndarray, generation: int = 0) -> MapIndex:
    """A new index of ``config`` over ``descriptors`` (N, D), its files (of ``generation``) written
    atomically beside any other index of ``root`` (which stays valid until the caller switches over)."""
    dim = descriptors.shape[1]
    if config.kind == "flat":
        flat = faiss.IndexFlatL2(dim)
        for start in range(0, len(descriptors), ADD_CHUNK):
            flat.add(np.ascontiguousarray(descriptors[start : start + ADD_CHUNK], dtype=np.float32))
        _write_index(flat, generation_file(root, FLAT_FILE, generation))
        return FlatIndex(root, dim, generation)
    raw = generation_file(root, RAW_FILE, generation)
    if not _same_file_rows(raw, descriptors):
        write_atomically(raw, lambda tmp: _write_rows(tmp, descriptors))
    index = CompressedIndex(root, config, dim, generation)
    index.train_if_ready()
    return index


def _same_file_rows(path: Path, descriptors: np.ndarray) -> bool:
    """Whether ``descriptors`` already is the memory map of ``path``."""
    return (
        isinstance(descriptors, np.memmap)
        and descriptors.filename is not None
        and Path(descriptors.filename).resolve() == path.resolve()
    )


class FlatIndex(MapIndex):
    """Exact search over every descriptor in memory (``IndexFlatL2``)."""

    def __init__(self, root: Path, dim: int, generation: int = 0):
        self.config = IndexConfig(kind="flat")
        self.root = root
        self.path = generation_file(root, FLAT_FILE, generation)
        self.index = faiss.read_index(str(self.path)) if self.path.is_file() else faiss.IndexFlatL2(dim)

    def __len__(self) -> int:
        return self.index.ntotal

    def add(self, descriptors: np.ndarray) -> None:
        self.index.add(np.ascontiguousarray(descriptors, dtype=np.float32))
        _write_index(self.index, self.path)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        params = None if self._selector is None else faiss.SearchParameters(sel=self._selector)
        distances, indices = self.index.search(np.ascontiguousarray(queries, dtype=np.float32), k, params=params)
        return indices, distances

    def compacted(self, keep: np.ndarray, generation: int) -> FlatIndex:
        return build_index(self.root, self.config, _RowsOf(self.descriptors, keep, self.index.d), generation)

    def descriptors(self, rows: np.ndarray | None = None) -> np.ndarray:
        if rows is None:
            return self.index.reconstruct_n(0, self.index.ntotal) if self.index.ntotal else np.zeros((0, self.index.d))
        rows = np.asarray(rows, dtype=np.int64)
        return self.index.reconstruct_batch(rows) if len(rows) else np.zeros((0, self.index.d), np.float32)

    def truncate(self, n: int) -> None:
        if self.index.ntotal > n:
            self.index.remove_ids(np.arange(n, self.index.ntotal, dtype=np.int64))
            _write_index(self.index, self.path)

    def files(self) -> list[Path]:
        return [self.path]


class CompressedIndex(MapIndex):
    """Codes in memory (``ivfpq`` or ``hnsw``), full descriptors memory-mapped, short list re-ranked exactly."""

    def __init__(self, root: Path, config: IndexConfig, dim: int, generation: int = 0):
        self.config = config
        self.root = root
        self.dim = dim
        self.raw_path = generation_file(root, RAW_FILE, generation)
        self.path = generation_file(root, f"index-{index_label(config)}.faiss", generation)
        self.index: faiss.Index | None = faiss.read_index(str(self.path)) if self.path.is_file() else None
        self._warned = False
        self._map_rows()
        if self.index is not None:
            self._set_search_parameters()

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def trained(self) -> bool:
        return self.index is not None

    def add(self, descriptors: np.ndarray) -> None:
        descriptors = np.ascontiguousarray(descriptors, dtype=np.float32)
        with self.raw_path.open("ab") as handle:
            handle.write(descriptors.tobytes())
            handle.flush()
            os.fsync(handle.fileno())
        self._map_rows()
        if self.index is None:
            self.train_if_ready()
        else:
            self.index.add(descriptors)
            _write_index(self.index, self.path)

    def train_if_ready(self) -> None:
        """Train the quantisers on (a sample of) the stored descriptors and add them all, once there are
        ``min_train`` of them; the index file is written atomically."""
        n = len(self.rows)
        if self.index is not None or n < self.config.min_train:
            return
        sample = self.rows[np.linspace(0, n - 1, min(n, self.config.max_train)).astype(np.int64)]
        index = faiss.index_factory(self.dim, factory_string(self.config, self.dim, n, len(sample)))
        _training_settings(index, self.config)
        index.train(np.ascontiguousarray(sample, dtype=np.float32))
        for start in range(0, n, ADD_CHUNK):
            index.add(np.ascontiguousarray(self.rows[start : start + ADD_CHUNK], dtype=np.float32))
        _write_index(index, self.path)
        self.index = index
        self._set_search_parameters()

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        if self.index is None:
            if not self._warned:
                warnings.warn(
                    f"{self.root}: {len(self)} descriptors, fewer than the {self.config.min_train} the "
                    f"{self.config.kind} quantisers need; searching exactly (flat) until there are",
                    stacklevel=3,
                )
                self._warned = True
            return self._exact(queries, k)
        _, shortlist = self.index.search(queries, min(self.live, self.config.shortlist * k), params=self._params())
        indices = np.empty((len(queries), k), dtype=np.int64)
        distances = np.empty((len(queries), k), dtype=np.float32)
        for q, rows in enumerate(shortlist):
            rows = np.sort(rows[rows >= 0])  # sorted rows read the memory map in file order
            exact = ((self.rows[rows] - queries[q]) ** 2).sum(axis=1)
            if len(rows) < k:  # the visited lists held too few: this query is searched exactly
                indices[q : q + 1], distances[q : q + 1] = self._exact(queries[q : q + 1], k)
                continue
            order = np.argsort(exact, kind="stable")[:k]
            indices[q], distances[q] = rows[order], exact[order]
        return indices, distances

    def _params(self) -> faiss.SearchParameters | None:
        """The removed rows' selector, with this index's own breadth (search parameters replace it)."""
        if self._selector is None:
            return None
        if self.config.kind == "ivfpq":
            return faiss.SearchParametersIVF(sel=self._selector, nprobe=self.config.nprobe)
        return faiss.SearchParametersHNSW(sel=self._selector, efSearch=self.config.ef_search)

    def _exact(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, k) positions and distances of the exact k-NN over the live rows."""
        if not len(self.removed):
            distances, indices = faiss.knn(queries, np.ascontiguousarray(self.rows), k)
            return indices, distances
        keep = np.setdiff1d(np.arange(len(self)), self.removed)
        distances, indices = faiss.knn(queries, np.ascontiguousarray(self.rows[keep]), k)
        return keep[indices], distances

    def descriptors(self, rows: np.ndarray | None = None) -> np.ndarray:
        """All rows as the read-only memory map itself (nothing loaded), or a copy of ``rows``."""
        return self.rows if rows is None else np.array(self.rows[np.asarray(rows, dtype=np.int64)])

    def compacted(self, keep: np.ndarray, generation: int) -> CompressedIndex:
        """The kept rows copied in chunks; a trained index keeps its quantisers (no training again) and
        gets the kept rows added to an emptied copy of itself."""
        raw = generation_file(self.root, RAW_FILE, generation)
        write_atomically(raw, lambda tmp: _write_rows(tmp, _RowsOf(self.descriptors, keep, self.dim)))
        if self.index is not None:
            index = faiss.clone_index(self.index)
            index.reset()
            rows = np.memmap(raw, dtype=np.float32, mode="r", shape=(len(keep), self.dim))
            for start in range(0, len(keep), ADD_CHUNK):
                index.add(np.ascontiguousarray(rows[start : start + ADD_CHUNK]))
            _write_index(index, generation_file(self.root, f"index-{index_label(self.config)}.faiss", generation))
        return CompressedIndex(self.root, self.config, self.dim, generation)

    def truncate(self, n: int) -> None:
        if len(self.rows) > n:
            os.truncate(self.raw_path, n * self.dim * 4)
            self._map_rows()
        if self.index is not None and self.index.ntotal > n:
            try:
                self.index.remove_ids(faiss.IDSelectorRange(n, self.index.ntotal))
                _write_index(self.index, self.path)
            except RuntimeError:  # HNSW cannot remove: train again on what was committed
                self.path.unlink()
                self.index = None
                self.train_if_ready()

    def files(self) -> list[Path]:
        return [self.raw_path, self.path]

    def _map_rows(self) -> None:
        size = self.raw_path.stat().st_size if self.raw_path.is_file() else 0
        n = size // (4 * self.dim)
        self.rows = (
            np.memmap(self.raw_path, dtype=np.float32, mode="r", shape=(n, self.dim))
            if n
            else np.zeros((0, self.dim), np.float32)
        )

    def _set_search_parameters(self) -> None:
        config = self.config
        name, value = ("nprobe", config.nprobe) if config.kind == "ivfpq" else ("efSearch", config.ef_search)
        faiss.ParameterSpace().set_index_parameter(self.index, name, value)


def factory_string(config: IndexConfig, dim: int, n: int, n_train: int) -> str:
    """The faiss factory string of ``config`` for ``n`` descriptors of ``dim`` (``n_train`` to train on).

    Raises:
        ValueError: more code bytes than the descriptor has dimensions.
    """
    m = config.code_bytes
    if m > dim:
        raise ValueError(f"index code_bytes={m} exceeds the descriptor's {dim} dimensions; choose fewer")
    rotated = min(4 * m, dim - dim % m)  # OPQ output: 4 dimensions per sub-quantiser at most
    if config.kind == "hnsw":
        return f"OPQ{m}_{rotated},HNSW{config.hnsw_m}_PQ{m}"
    nlist = config.nlist or auto_nlist(n, n_train)
    return f"OPQ{m}_{rotated},IVF{nlist},PQ{m}"


def _training_settings(index: faiss.Index, config: IndexConfig) -> None:
    """Fewer OPQ iterations than faiss's 50, and no polysemous training of the PQ (minutes of simulated
    annealing for a code order that the exact re-ranking makes useless)."""
    transform = faiss.downcast_index(index)
    faiss.downcast_VectorTransform(transform.chain.at(0)).niter = config.opq_iterations
    inner = faiss.downcast_index(transform.index)
    quantised = inner if config.kind == "ivfpq" else faiss.downcast_index(inner.storage)
    quantised.do_polysemous_training = False


def auto_nlist(n: int, n_train: int) -> int:
    """A power of two near 4 * sqrt(n), with at least 39 training descriptors per list."""
    target = min(4 * math.sqrt(n), n_train / 39)
    return max(1, 2 ** int(math.log2(max(1.0, target))))


def index_label(config: IndexConfig) -> str:
    """A short name for the settings that shape an index file (not the query-time ones)."""
    if config.kind == "flat":
        return "flat"
    shape = replace(config, nprobe=1, ef_search=1, shortlist=1)
    digest = hashlib.sha256(repr(shape).encode()).hexdigest()[:8]
    return f"{config.kind}{config.code_bytes}-{digest}"


class _RowsOf:
    """Rows ``keep`` of an index, read ``ADD_CHUNK`` at a time by slicing (what :func:`_write_rows` and
    :func:`build_index` read), so a compaction never holds every descriptor at once."""

    def __init__(self, read, keep: np.ndarray, dim: int):
        self.read, self.keep, self.shape = read, np.asarray(keep, dtype=np.int64), (len(keep), dim)

    def __len__(self) -> int:
        return len(self.keep)

    def __getitem__(self, rows: slice) -> np.ndarray:
        positions = self.keep[rows]
        return self.read(positions) if len(positions) else np.zeros((0, self.shape[1]), np.float32)


def _write_rows(path: str, descriptors: np.ndarray) -> None:
    with open(path, "wb") as handle:
        for start in range(0, len(descriptors), ADD_CHUNK):
            handle.write(np.ascontiguousarray(descriptors[start : start + ADD_CHUNK], dtype=np.float32).tobytes())
        handle.flush()
        os.fsync(handle.fileno())


def _write_index(index: faiss.Index, path: Path) -> None:
    write_atomically(path, lambda tmp: faiss.write_index(index, tmp))
