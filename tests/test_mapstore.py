"""The persistent map: round trip, repair of an interrupted write, one writer at a time, refusal of another
configuration."""

from __future__ import annotations

import sys
import threading
import warnings

import faiss
import numpy as np
import pytest

from textinplace.config import IndexConfig, ModelConfig
from textinplace.datasets.layout import Pose
from textinplace.mapindex import FLAT_FILE, RAW_FILE
from textinplace.mapstore import LOCK_FILE, MapError, MapRecord, MapStore
from textinplace.text.spotter import TextBox

SMALL = {"code_bytes": 8, "min_train": 256, "nlist": 8, "opq_iterations": 2}
KINDS = [IndexConfig(), IndexConfig(kind="ivfpq", **SMALL), IndexConfig(kind="hnsw", **SMALL)]


def records(n: int, start: int = 0) -> list[MapRecord]:
    box = TextBox("401", 0.9, ((0, 0), (10, 0), (10, 5), (0, 5)))
    return [
        MapRecord(f"img{i}.jpg", f"/data/img{i}.jpg", Pose(i, 0, 4, 90.0), [box], {"sts": 0.1})
        for i in range(start, start + n)
    ]


def unit(n: int, dim: int = 8, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_round_trip_and_search(tmp_path):
    model = ModelConfig(backbone="effnet")
    store = MapStore.create(tmp_path / "map", model, 8)
    vectors = unit(5)
    store.add(records(5), vectors)
    store.close()
    again = MapStore.open(tmp_path / "map")
    assert len(again) == 5 and "img3.jpg" in again and again.model == model
    found, distances = again.search(vectors[[3]], 2)
    assert found[0][0] == 3 and distances[0][0] == pytest.approx(0.0, abs=1e-6)
    record = again.records([3])[0]
    assert record.pose == Pose(3, 0, 4, 90.0) and record.texts[0].text == "401" and record.seconds == {"sts": 0.1}
    np.testing.assert_allclose(again.descriptors(), vectors, atol=1e-6)


def places(n: int, dim: int = 32, seed: int = 0) -> np.ndarray:
    """(n, dim) unit descriptors of n // 4 places seen 4 times each (neighbours worth finding)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n // 4 + 1, dim))
    x = (centres[np.arange(n) // 4] + 0.3 * rng.normal(size=(n, dim))).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


@pytest.mark.parametrize("index", KINDS, ids=lambda c: c.kind)
def test_interrupted_write_is_repaired_on_open(tmp_path, index):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 32, index)
    vectors = places(300)
    store.add(records(290), vectors[:290])  # past min_train: the compressed kinds are trained
    store.index.add(vectors[290:])  # the descriptors reached the disk, the rows never did
    store.close()
    repaired = MapStore.open(tmp_path / "map")
    assert len(repaired) == 290 and len(repaired.records()) == 290 and repaired.index.config == index
    repaired.add(records(10, start=290), vectors[290:])
    assert [r.key for r in repaired.records()] == [f"img{i}.jpg" for i in range(300)]
    np.testing.assert_allclose(repaired.descriptors(), vectors, atol=1e-6)
    found, _ = repaired.search(vectors[290:], 1)
    assert list(found[:, 0]) == list(range(290, 300))


@pytest.mark.skipif(sys.platform == "win32", reason="no advisory locks on Windows")
def test_a_second_writer_is_refused_instead_of_interleaving_its_batches(tmp_path):
    first = MapStore.create(tmp_path / "map", ModelConfig(), 8)
    second = MapStore.open(tmp_path / "map")  # another process's view of the same map
    first.add(records(3), unit(3))
    with pytest.raises(MapError, match="another process added to this map since it was opened"):
        second.add(records(2, start=3), unit(2, seed=1))
    second.close()
    again = MapStore.open(tmp_path / "map")  # the first one still open: it holds no lock between batches
    again.add(records(2, start=3), unit(2, seed=1))
    with pytest.raises(MapError, match="open it again"):
        first.add(records(1, start=5), unit(1, seed=2))
    assert [r.key for r in again.records()] == [f"img{i}.jpg" for i in range(5)] and len(again) == 5
    np.testing.assert_allclose(MapStore.open(tmp_path / "map").descriptors()[3:], unit(2, seed=1), atol=1e-6)


@pytest.mark.skipif(sys.platform == "win32", reason="no advisory locks on Windows")
def test_writers_creating_one_new_map_at_once_all_get_it(tmp_path):
    start = threading.Barrier(8)
    stores, errors = [], []

    def create(root):
        start.wait()
        try:
            stores.append(MapStore.create(root, ModelConfig(), 8))
        except Exception as error:  # noqa: BLE001 - the test reports whatever a creator raised
            errors.append(error)

    for attempt in range(5):  # each attempt a new folder, eight creators released together
        root = tmp_path / f"map{attempt}"
        threads = [threading.Thread(target=create, args=(root,)) for _ in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert errors == [] and len(stores) == 40
    assert {store.fingerprint for store in stores} == {ModelConfig().fingerprint()}
    store = MapStore.open(tmp_path / "map0")  # each one a map to add to
    store.add(records(2), unit(2))
    assert len(MapStore.open(tmp_path / "map0")) == 2


@pytest.mark.parametrize("index", KINDS[1:], ids=lambda c: c.kind)
def test_compressed_index_trains_once_enough_then_reranks_exactly(tmp_path, index):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 32, index)
    vectors = places(400)
    queries = vectors + 0.02 * np.random.default_rng(1).normal(size=vectors.shape).astype(np.float32)
    store.add(records(200), vectors[:200])
    assert not (tmp_path / "map" / f"index-{index.kind}").with_suffix("").exists()
    with pytest.warns(UserWarning, match="fewer than the 256 .* searching exactly"):
        small, _ = store.search(queries[:200], 5)
    exact_distances, exact = faiss.knn(queries[:200], vectors[:200], 5)
    np.testing.assert_array_equal(small, exact)
    for start in range(200, 400, 50):  # trained at 256, then added to incrementally
        store.add(records(50, start), vectors[start : start + 50])
    assert store.index.trained and store.index.index.ntotal == 400
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        found, distances = store.search(queries, 10)
    exact_distances, exact = faiss.knn(queries, vectors, 10)
    assert np.mean(found[:, 0] == exact[:, 0]) >= 0.97  # top-1 as good as exact
    np.testing.assert_allclose(distances, ((vectors[found] - queries[:, None]) ** 2).sum(-1), rtol=1e-4, atol=1e-5)
    assert np.all(np.diff(distances, axis=1) >= 0)


def test_convert_changes_only_the_index(tmp_path):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 32)
    vectors = places(300)
    store.add(records(300), vectors)
    ivfpq = IndexConfig(kind="ivfpq", **SMALL)
    store.convert(ivfpq)
    store.close()
    again = MapStore.open(tmp_path / "map")
    assert again.index.config == ivfpq and again.index.trained and len(again) == 300
    assert (tmp_path / "map" / RAW_FILE).is_file() and not (tmp_path / "map" / FLAT_FILE).exists()
    assert again.search(vectors[:20], 1)[0][:, 0].tolist() == list(range(20))
    again.convert(IndexConfig(kind="hnsw", **SMALL))
    again.convert(IndexConfig())
    assert sorted(p.name for p in (tmp_path / "map").iterdir()) == [LOCK_FILE, FLAT_FILE, "map.sqlite"]
    np.testing.assert_allclose(again.descriptors(), vectors, atol=1e-6)
    assert [r.key for r in again.records()] == [f"img{i}.jpg" for i in range(300)]
    with pytest.raises(MapError, match="map convert"):
        MapStore.create(tmp_path / "map", ModelConfig(), 32, ivfpq)


@pytest.mark.parametrize("index", KINDS, ids=lambda c: c.kind)
def test_another_configuration_is_refused(tmp_path, index):
    MapStore.create(tmp_path / "map", ModelConfig(backbone="effnet"), 8, index).close()
    with pytest.raises(MapError, match="another configuration.*backbone=effnet"):
        MapStore.create(tmp_path / "map", ModelConfig(backbone="ppocr"), 8, index)
    assert MapStore.create(tmp_path / "map", ModelConfig(backbone="effnet"), 8).index.config == index
    with pytest.raises(MapError, match="no map here"):
        MapStore.open(tmp_path / "elsewhere")
    with pytest.raises(MapError, match="empty"):
        MapStore.open(tmp_path / "map").search(unit(1), 3)


def test_a_duplicate_key_is_refused_before_anything_is_written(tmp_path):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 8)
    store.add(records(3), unit(3))
    with pytest.raises(MapError, match=r"img2\.jpg already in the map"):
        store.add(records(2, start=2), unit(2, seed=1))  # img2 is there, img3 is new
    twice = records(1, start=5) * 2
    with pytest.raises(MapError, match=r"img5\.jpg.*twice in this batch"):
        store.add(twice, unit(2, seed=2))
    assert len(store.index) == len(store.records()) == 3 and "img3.jpg" not in store
    store.add(records(2, start=3), unit(2, seed=3))  # the map is consistent: a normal add works
    again = MapStore.open(tmp_path / "map")
    assert len(again.index) == len(again.records()) == 5
    np.testing.assert_allclose(again.descriptors()[3:], unit(2, seed=3), atol=1e-6)
