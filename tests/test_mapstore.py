"""The persistent map: round trip, repair of an interrupted write, refusal of another configuration."""

from __future__ import annotations

import numpy as np
import pytest

from textinplace.config import ModelConfig
from textinplace.datasets.layout import Pose
from textinplace.mapstore import INDEX_FILE, MapError, MapRecord, MapStore, _write_index
from textinplace.text.spotter import TextBox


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


def test_interrupted_write_is_repaired_on_open(tmp_path):
    store = MapStore.create(tmp_path / "map", ModelConfig(), 8)
    store.add(records(3), unit(3))
    store.index.add(unit(2, seed=1))  # the index reached the disk, the rows never did
    _write_index(store.index, tmp_path / "map" / INDEX_FILE)
    store.close()
    repaired = MapStore.open(tmp_path / "map")
    assert len(repaired) == 3 and len(repaired.records()) == 3
    repaired.add(records(2, start=3), unit(2, seed=2))
    assert [r.key for r in repaired.records()] == [f"img{i}.jpg" for i in range(5)]


def test_another_configuration_is_refused(tmp_path):
    MapStore.create(tmp_path / "map", ModelConfig(backbone="effnet"), 8).close()
    with pytest.raises(MapError, match="another configuration.*backbone=effnet"):
        MapStore.create(tmp_path / "map", ModelConfig(backbone="ppocr"), 8)
    with pytest.raises(MapError, match="no map here"):
        MapStore.open(tmp_path / "elsewhere")
    with pytest.raises(MapError, match="empty"):
        MapStore.open(tmp_path / "map").search(unit(1), 3)
