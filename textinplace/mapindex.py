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
    """The nearest-neighbour structure of one map folder."""

    config: IndexConfig

    def __len__(self) -> int:
        raise NotImplementedError

    def add(self, descriptors: np.ndarray) -> None:
        """Append (N, D) float32 descriptors, written to disk before returning."""
        raise NotImplementedError

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(Q, D) -> (Q, k) row indices and exact squared L2 distances, nearest first (k <= len)."""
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


def open_index(root: Path, config: IndexConfig, dim: int) -> MapIndex:
    """The index of kind ``config.kind`` stored in ``root`` (empty when its files are absent)."""
    return FlatIndex(root, dim) if config.kind == "flat" else CompressedIndex(root, config, dim)


def build_index(root: Path, config: IndexConfig, descriptors: np.ndarray) -> MapIndex:
    """A new index of ``config`` over ``descriptors`` (N, D), its files written atomically beside any
    other index of ``root`` (which stays valid until the caller switches over)."""
    dim = descriptors.shape[1]
    if config.kind == "flat":
        flat = faiss.IndexFlatL2(dim)
        for start in range(0, len(descriptors), ADD_CHUNK):
            flat.add(np.ascontiguousarray(descriptors[start : start + ADD_CHUNK], dtype=np.float32))
        _write_index(flat, root / FLAT_FILE)
        return FlatIndex(root, dim)
    raw = root / RAW_FILE
    if not _same_file_rows(raw, descriptors):
        write_atomically(raw, lambda tmp: _write_rows(tmp, descriptors))
    index = CompressedIndex(root, config, dim)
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

    def __init__(self, root: Path, dim: int):
        self.config = IndexConfig(kind="flat")
        self.path = root / FLAT_FILE
        self.index = faiss.read_index(str(self.path)) if self.path.is_file() else faiss.IndexFlatL2(dim)

    def __len__(self) -> int:
        return self.index.ntotal

    def add(self, descriptors: np.ndarray) -> None:
        self.index.add(np.ascontiguousarray(descriptors, dtype=np.float32))
        _write_index(self.index, self.path)

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        distances, indices = self.index.search(np.ascontiguousarray(queries, dtype=np.float32), k)
        return indices, distances

    def descriptors(self, rows: np.ndarray | None = None) -> np.ndarray:
        if rows is None:
            return self.index.reconstruct_n(0, self.index.ntotal) if self.index.ntotal else np.zeros((0, self.index.d))
        return np.stack([self.index.reconstruct(int(r)) for r in rows]) if len(rows) else np.zeros((0, self.index.d))

    def truncate(self, n: int) -> None:
        if self.index.ntotal > n:
            self.index.remove_ids(np.arange(n, self.index.ntotal, dtype=np.int64))
            _write_index(self.index, self.path)

    def files(self) -> list[Path]:
        return [self.path]


class CompressedIndex(MapIndex):
    """Codes in memory (``ivfpq`` or ``hnsw``), full descriptors memory-mapped, short list re-ranked exactly."""

    def __init__(self, root: Path, config: IndexConfig, dim: int):
        self.config = config
        self.root = root
        self.dim = dim
        self.raw_path = root / RAW_FILE
        self.path = root / f"index-{index_label(config)}.faiss"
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
            distances, indices = faiss.knn(queries, np.ascontiguousarray(self.rows), k)
            return indices, distances
        _, shortlist = self.index.search(queries, min(len(self), self.config.shortlist * k))
        indices = np.empty((len(queries), k), dtype=np.int64)
        distances = np.empty((len(queries), k), dtype=np.float32)
        for q, rows in enumerate(shortlist):
            rows = np.sort(rows[rows >= 0])  # sorted rows read the memory map in file order
            exact = ((self.rows[rows] - queries[q]) ** 2).sum(axis=1)
            if len(rows) < k:  # the visited lists held too few: this query is searched exactly
                exact_distances, exact_rows = faiss.knn(queries[q : q + 1], np.ascontiguousarray(self.rows), k)
                indices[q], distances[q] = exact_rows[0], exact_distances[0]
                continue
            order = np.argsort(exact, kind="stable")[:k]
            indices[q], distances[q] = rows[order], exact[order]
        return indices, distances

    def descriptors(self, rows: np.ndarray | None = None) -> np.ndarray:
        """All rows as the read-only memory map itself (nothing loaded), or a copy of ``rows``."""
        return self.rows if rows is None else np.array(self.rows[np.asarray(rows, dtype=np.int64)])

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


def _write_rows(path: str, descriptors: np.ndarray) -> None:
    with open(path, "wb") as handle:
        for start in range(0, len(descriptors), ADD_CHUNK):
            handle.write(np.ascontiguousarray(descriptors[start : start + ADD_CHUNK], dtype=np.float32).tobytes())
        handle.flush()
        os.fsync(handle.fileno())


def _write_index(index: faiss.Index, path: Path) -> None:
    write_atomically(path, lambda tmp: faiss.write_index(index, tmp))
