"""The persistent map: round trip, repair of an interrupted write, one writer at a time, refusal of another
configuration."""

from __future__ import annotations

import datetime
import os
import subprocess
import sys
import threading
import time
import warnings
import zlib
from pathlib import Path

import faiss
import numpy as np
import pytest

from textinplace.config import IndexConfig, ModelConfig
from textinplace.datasets.layout import Pose
from textinplace.mapindex import FLAT_FILE, RAW_FILE
from textinplace.mapstore import LOCK_FILE, MapError, MapRecord, MapStore, merge_maps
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
    with pytest.raises(MapError, match="another process changed this map since it was opened"):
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


# ---- removing, replacing, compacting, merging (issue 24)

EXHAUSTIVE = {**SMALL, "shortlist": 64}  # the short list holds every image of these small maps: exact answers
REMOVABLE = [
    IndexConfig(),
    IndexConfig(kind="ivfpq", **EXHAUSTIVE),
    IndexConfig(kind="hnsw", ef_search=64, **EXHAUSTIVE),
]


def keyed(keys: list[str], dim: int = 16) -> np.ndarray:
    """(len(keys), dim) unit descriptors, each a function of its key alone."""
    rows = [np.random.default_rng(zlib.crc32(k.encode())).normal(size=dim) for k in keys]
    x = np.array(rows, dtype=np.float32).reshape(-1, dim)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def keyed_records(keys: list[str]) -> list[MapRecord]:
    return [MapRecord(k, f"/data/{k}", Pose(float(i), 0.0, i % 3, None), [], {}) for i, k in enumerate(keys)]


def top_keys(store: MapStore, queries: np.ndarray, k: int) -> list[list[str]]:
    found, _ = store.search(queries, k)
    keys = [r.key for r in store.records()]
    return [[keys[i] for i in row] for row in found]


@pytest.mark.parametrize("index", REMOVABLE, ids=lambda c: c.kind)
def test_removing_b_from_a_plus_b_answers_as_a_map_of_a_alone(tmp_path, index):
    a = [f"a{i}" for i in range(300)]
    b = [f"b{i}" for i in range(100)]
    both = [k for pair in zip(a[:100], b) for k in pair] + a[100:]  # A and B interleaved, as two runs merged
    queries = keyed([f"q{i}" for i in range(40)]) + 0.3 * keyed(a[:40])
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    alone = MapStore.create(tmp_path / "a", ModelConfig(), 16, index)
    alone.add(keyed_records(a), keyed(a))
    store = MapStore.create(tmp_path / "ab", ModelConfig(), 16, index)
    store.add(keyed_records(both), keyed(both))
    store.remove(b[:40])  # 10 % of the positions: skipped, not yet compacted
    assert len(store.index.removed) == 40 and len(store) == 360 and store.generation == 0
    store.remove(b[40:])  # 25 %: compacted into the next generation
    assert len(store.index.removed) == 0 and len(store.index) == len(store) == 300 and store.generation == 1
    reopened = MapStore.open(tmp_path / "ab")
    for candidate in (store, reopened):
        assert sorted(r.key for r in candidate.records()) == sorted(a)
        assert top_keys(candidate, queries, 10) == top_keys(alone, queries, 10)
    np.testing.assert_allclose(reopened.descriptors(), keyed([r.key for r in reopened.records()]), atol=1e-6)
    assert not any(".g0." in p.name or p.name in ("descriptors.faiss", "descriptors.f32") for p in store.root.iterdir())


@pytest.mark.parametrize("index", REMOVABLE, ids=lambda c: c.kind)
def test_removed_images_are_skipped_before_compaction_and_rows_follow(tmp_path, index):
    keys = [f"k{i}" for i in range(300)]
    store = MapStore.create(tmp_path / "map", ModelConfig(), 16, index)
    store.add(keyed_records(keys), keyed(keys))
    gone = keys[::10]
    store.remove(gone)
    kept = [k for k in keys if k not in gone]
    assert [r.key for r in store.records()] == kept and len(store) == 270
    np.testing.assert_allclose(store.descriptors(), keyed(kept), atol=1e-6)
    np.testing.assert_allclose(store.descriptors([0, 9]), keyed([kept[0], kept[9]]), atol=1e-6)
    assert top_keys(store, keyed(gone), 1) != [[k] for k in gone]  # a removed image is never found
    assert all(row[0] == k for row, k in zip(top_keys(store, keyed(kept), 1), kept))  # each kept one finds itself
    store.add(keyed_records(["new"]), keyed(["new"]))  # an add after a removal gets the next position
    assert top_keys(store, keyed(["new"]), 1) == [["new"]] and store.records([270])[0].key == "new"
    store.compact()
    assert len(store.index) == len(store) == 271 and top_keys(store, keyed(["new"]), 1) == [["new"]]


def test_bad_removals_change_nothing_and_the_log_tells_what_happened(tmp_path):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 16)
    keys = [f"k{i}" for i in range(6)]
    store.add(keyed_records(keys), keyed(keys), command="test add")
    with pytest.raises(MapError, match=r"nope not in the map; nothing was changed"):
        store.remove(["k1", "nope"])
    with pytest.raises(MapError, match=r"k2 already in the map"):
        store.change(["k1"], keyed_records(["k1", "k2"]), keyed(["k1", "k2"]))
    assert len(store) == 6 and [c.action for c in store.log()] == ["added"]
    store.change(["k1", "k3"], keyed_records(["k1"]), keyed(["k1"]), command="test replace")
    assert [r.key for r in store.records()] == ["k0", "k2", "k4", "k5", "k1"]
    log = MapStore.open(tmp_path / "map").log()
    assert [(c.action, c.command, c.keys) for c in log] == [
        ("added", "test add", keys),
        ("removed", "test replace", ["k1", "k3"]),
        ("added", "test replace", ["k1"]),
        ("compacted", "test replace", []),  # 2 of 7 positions removed: past COMPACT_SHARE
    ]
    with pytest.raises(MapError, match="building 'north wing'.*A-Z"):
        store.set_building("north wing")
    assert store.building is None
    store.set_building("north")
    assert MapStore.open(tmp_path / "map").building == "north" and store.log()[-1].action == "building"


def test_select_by_floor_key_and_age(tmp_path):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 16)
    keys = [f"run1/k{i}" for i in range(6)]
    store.add(keyed_records(keys), keyed(keys))  # floors 0, 1, 2, 0, 1, 2
    assert store.select("floor=1") == ["run1/k1", "run1/k4"]
    assert store.select("floor=1,2 and key=run1/k[0-2]") == ["run1/k1", "run1/k2"]
    added = datetime.datetime.fromisoformat(store.log()[0].time)
    assert store.select(older_than=added) == [] and store.select(older_than=added + datetime.timedelta(seconds=1))
    for bad in ("floor", "height=3", "floor=three"):
        with pytest.raises(MapError, match="--where"):
            store.select(bad)


def test_merge_keeps_keys_unique_and_refuses_other_models_and_buildings(tmp_path):
    first, second = (
        MapStore.create(tmp_path / "a", ModelConfig(), 16),
        MapStore.create(tmp_path / "b", ModelConfig(), 16),
    )
    first.add(keyed_records(["x0", "x1"]), keyed(["x0", "x1"]))
    second.add(keyed_records(["y0", "x1"]), keyed(["y0", "x1"]))
    with pytest.raises(MapError, match=r"x1 in both .*a and .*b; nothing was merged"):
        merge_maps([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    second.remove(["x1"])
    merged = merge_maps([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    assert [r.key for r in merged.records()] == ["x0", "x1", "y0"]
    np.testing.assert_allclose(merged.descriptors(), keyed(["x0", "x1", "y0"]), atol=1e-6)
    with pytest.raises(MapError, match="already exists"):
        merge_maps([tmp_path / "a", tmp_path / "b"], tmp_path / "out")
    MapStore.create(tmp_path / "c", ModelConfig(backbone="resnet50"), 16).close()
    with pytest.raises(MapError, match="another configuration.*only maps of one configuration merge"):
        merge_maps([tmp_path / "a", tmp_path / "c"], tmp_path / "out2")
    second.set_building("south")
    with pytest.raises(MapError, match="building south.*serve the maps side by side"):
        merge_maps([tmp_path / "a", tmp_path / "b"], tmp_path / "out2")
    assert not (tmp_path / "out2").exists() and not list(tmp_path.glob(".out2*"))


def test_maps_of_two_buildings_merge_into_one_map_of_both(tmp_path):
    north, south = (MapStore.create(tmp_path / n, ModelConfig(), 16) for n in ("north", "south"))
    north.add(keyed_records(["x0", "x1"]), keyed(["x0", "x1"]))
    south.add(keyed_records(["y0", "x1"]), keyed(["y0", "x1"]))
    north.set_building("north")
    with pytest.raises(MapError, match=r"south has no building name and .*north is of building north: name it"):
        merge_maps([tmp_path / "north", tmp_path / "south"], tmp_path / "out")
    assert not (tmp_path / "out").exists()
    south.set_building("south")
    merged = merge_maps([tmp_path / "north", tmp_path / "south"], tmp_path / "out")
    # x1 is a key of both buildings: each gets its building's name in front; the others keep theirs
    assert [r.key for r in merged.records()] == ["x0", "north/x1", "y0", "south/x1"]
    assert [r.pose.building for r in merged.records()] == ["north", "north", "south", "south"]
    assert merged.buildings == ["north", "south"] and merged.building is None and merged.names_per_image
    np.testing.assert_allclose(merged.descriptors(), keyed(["x0", "x1", "y0", "x1"]), atol=1e-6)
    assert merged.select("building=south and floor=1") == ["south/x1"]
    assert [c.action for c in merged.log()][:2] == ["building", "added"]
    # a map of several: each image names its building; bad input changes nothing
    with pytest.raises(MapError, match=r"holds several buildings \(north, south\); z0 name no building"):
        merged.add(keyed_records(["z0"]), keyed(["z0"]))
    with pytest.raises(MapError, match=r"an image's building 'west wing': use 1-64 of A-Z"):
        merged.add([MapRecord("z0", "/z0", Pose(0, 0, 1, None, "west wing"), [])], keyed(["z0"]))
    with pytest.raises(MapError, match="holds several buildings"):
        merged.set_building("campus")
    assert (
        len(MapStore.open(tmp_path / "out")) == 4
        and [c.action for c in MapStore.open(tmp_path / "out").log()][-1] == "added"
    )
    merged.add([MapRecord("z0", "/z0", Pose(0, 0, 1, None, "west"), [])], keyed(["z0"]))  # a third building
    assert MapStore.open(tmp_path / "out").buildings == ["north", "south", "west"]
    # an image of another building joins a map of one: it becomes a map of several
    north.add([MapRecord("n2", "/n2", Pose(0, 0, 2, None, "annex"), [])], keyed(["n2"]))
    again = MapStore.open(tmp_path / "north")
    assert [(r.key, r.pose.building) for r in again.records()] == [("x0", "north"), ("x1", "north"), ("n2", "annex")]
    assert again.building is None and again.buildings == ["annex", "north"]
    # maps of different models are still refused, with nothing written
    MapStore.create(tmp_path / "other", ModelConfig(backbone="resnet50"), 16).close()
    MapStore.open(tmp_path / "other").set_building("other")
    with pytest.raises(MapError, match="another configuration.*only maps of one configuration merge"):
        merge_maps([tmp_path / "north", tmp_path / "other"], tmp_path / "out2")
    assert not (tmp_path / "out2").exists() and not list(tmp_path.glob(".out2*"))
    unnamed = MapStore.create(tmp_path / "unnamed", ModelConfig(), 16)
    unnamed.add(keyed_records(["u0"]), keyed(["u0"]))
    with pytest.raises(MapError, match=r"building has no name, and images of south would join it"):
        unnamed.add([MapRecord("u1", "/u1", Pose(0, 0, 1, None, "south"), [])], keyed(["u1"]))
    assert len(MapStore.open(tmp_path / "unnamed")) == 1


def test_a_compaction_builds_without_the_guard_and_switches_under_it(tmp_path, monkeypatch):
    """A reader holding the guard (the Localizer's lock) is never kept waiting while the next index
    generation is built: only the switch takes it."""
    keys = [f"k{i}" for i in range(100)]
    store = MapStore.create(tmp_path / "map", ModelConfig(), 16)
    store.add(keyed_records(keys), keyed(keys))
    store.remove(keys[:10])  # 10 %: not yet compacted
    lock = threading.RLock()
    building, searched = threading.Event(), []
    real = type(store.index).compacted

    def slow_compacted(index, keep, generation):
        building.set()
        reader = threading.Thread(target=lambda: searched.append(search()))
        reader.start()
        reader.join(timeout=10)  # a reader that needs the guard: waits for ever if it is held
        searched.append("reader done" if not reader.is_alive() else "reader blocked")
        return real(index, keep, generation)

    def search():  # rows, not keys: the map's SQLite connection is the writer's
        with lock:
            return store.search(keyed(keys[30:40]), 1)[0][:, 0].tolist()

    monkeypatch.setattr(type(store.index), "compacted", slow_compacted)
    store.remove(keys[10:30], guard=lock)  # 30 %: compacted
    assert building.is_set() and searched[-1] == "reader done"
    assert searched[0] == list(range(10))  # keys[30:40] at rows 0-9, found in the old generation
    assert (
        store.generation == 1
        and len(store.index) == 70
        and top_keys(store, keyed(keys[30:40]), 1) == [[k] for k in keys[30:40]]
    )


def churn_step(step: int) -> tuple[list[str], list[str], bool]:
    """Step ``step`` of the churn below: (keys removed, keys added, compact after)."""
    removed = [f"s{step - 1}-{j}" for j in range(0, 40, 2)] if step else []
    return removed, [f"s{step}-{j}" for j in range(40)], step % 4 == 3


def churn_keys(steps: int) -> set[str]:
    """The map's keys after the first ``steps`` steps."""
    keys: set[str] = set()
    for step in range(steps):
        removed, added, _ = churn_step(step)
        keys = (keys - set(removed)) | set(added)
    return keys


def churn(root: str, kind: str) -> None:
    """Replace, remove, add and compact on the map ``root`` forever, printing each finished step (run in a
    subprocess that the test kills)."""
    index = next(c for c in REMOVABLE if c.kind == kind)
    store = MapStore.create(root, ModelConfig(), 16, index)
    lock = threading.RLock()  # as the Localizer's: a reader searches under it while the changes go on
    threading.Thread(target=read_forever, args=(store, lock), daemon=True).start()
    print("ready", flush=True)
    for step in range(10_000):
        removed, added, compact = churn_step(step)
        store.change(removed, keyed_records(added), keyed(added), guard=lock)
        if compact:
            store.compact(guard=lock)
        print(step, flush=True)


def read_forever(store: MapStore, lock: threading.RLock) -> None:
    """Search some live keys of ``store`` under ``lock`` for ever, as a Localizer's reader does; print
    "bad" when one does not find its own descriptor at its own row."""
    while True:
        try:
            with lock:
                keys = sorted(store._keys)[:5]
                if keys:
                    queries = keyed(keys)
                    found, distances = store.search(queries, 1)
                    same = np.allclose(store.descriptors(found[:, 0]), queries, atol=1e-5)
                    if (found < 0).any() or distances.max() > 1e-4 or not same:
                        print("bad", flush=True)
        except Exception as error:  # noqa: BLE001 - any failure of a reader is what the test looks for
            print("bad", repr(error).replace(" ", "_"), flush=True)
        time.sleep(0.002)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
@pytest.mark.parametrize("kind", ["flat", "ivfpq"])
def test_kill_9_at_any_point_of_removing_and_compacting_leaves_the_old_map_or_the_new(tmp_path, kind):
    rng = np.random.default_rng(0)
    here = str(Path(__file__).parent)
    code = f"import sys; sys.path.insert(0, {here!r}); import test_mapstore as t; t.churn(*sys.argv[1:])"
    for attempt in range(4):
        root = tmp_path / f"map{attempt}"
        child = subprocess.Popen(
            [sys.executable, "-c", code, str(root), kind], stdout=subprocess.PIPE, text=True, env=os.environ
        )
        assert child.stdout.readline().strip() == "ready"
        time.sleep(rng.uniform(0.2, 3.0))  # 4-60 steps: the quantisers are trained at step 9
        child.kill()
        lines = child.stdout.read().split()
        child.wait()
        assert "bad" not in lines  # a search during a change or a compaction saw the old map or the new one
        done = int(lines[-1]) + 1 if lines else 0  # steps acknowledged; the next one may have committed too
        store = MapStore.open(root)
        keys = [r.key for r in store.records()]
        assert set(keys) in (churn_keys(done), churn_keys(done + 1)) and len(keys) == len(store)
        assert len(store.index) - len(store.index.removed) == len(store)
        np.testing.assert_allclose(store.descriptors(), keyed(keys), atol=1e-6)
        assert [row[0] for row in top_keys(store, keyed(keys[::7]), 1)] == keys[::7]
        store.change(keys[:3], keyed_records(["after"]), keyed(["after"]))  # and it is a map to go on with
        assert len(MapStore.open(root)) == len(keys) - 2


def merge_forever(first: str, second: str, out: str) -> None:
    """Merge two maps into OUT/m0, OUT/m1, ... forever, printing each finished merge (killed by the test)."""
    print("ready", flush=True)
    for number in range(10_000):
        merge_maps([first, second], Path(out) / f"m{number}").close()
        print(number, flush=True)


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_kill_9_during_a_merge_leaves_no_merged_map_or_a_whole_one(tmp_path):
    halves = {"a": [f"a{i}" for i in range(600)], "b": [f"b{i}" for i in range(400)]}
    for name, keys in halves.items():
        MapStore.create(tmp_path / name, ModelConfig(), 16, REMOVABLE[1]).add(keyed_records(keys), keyed(keys))
    here = str(Path(__file__).parent)
    code = f"import sys; sys.path.insert(0, {here!r}); import test_mapstore as t; t.merge_forever(*sys.argv[1:])"
    out = tmp_path / "merged"
    out.mkdir()
    child = subprocess.Popen(
        [sys.executable, "-c", code, str(tmp_path / "a"), str(tmp_path / "b"), str(out)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout.readline().strip() == "ready"
    time.sleep(2.5)
    child.kill()
    lines = child.stdout.read().split()
    child.wait()
    done = int(lines[-1]) + 1 if lines else 0
    merged = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert merged in ({f"m{i}" for i in range(done)}, {f"m{i}" for i in range(done + 1)})
    for name in merged:
        store = MapStore.open(out / name)
        keys = [r.key for r in store.records()]
        assert keys == halves["a"] + halves["b"] and store.index.trained
        np.testing.assert_allclose(store.descriptors(), keyed(keys), atol=1e-6)
