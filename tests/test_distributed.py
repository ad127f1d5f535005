"""Indexing on a real local Ray runtime (2 CPUs) gives the single-process map of the same images."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from PIL import Image
from scenes import draw_place

from textinplace.api import Extractor, build_map
from textinplace.config import ModelConfig
from textinplace.datasets.layout import Pose, format_name
from textinplace.distributed import build_map_on_ray
from textinplace.distributed.ray_index import import_ray
from textinplace.mapstore import MapError, MapStore

MODEL = ModelConfig(vpr_side=320, det_side=640)  # small inputs keep the test short


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    root = tmp_path_factory.mktemp("ray_images")
    for floor in (1, 2):
        for place in (0, 1):
            name = format_name(Pose(30.0 * place, 0.0, floor, 0.0), f"f{floor}p{place}")
            Image.fromarray(draw_place(place, floor)).save(root / name, quality=95)
    return root


def test_ray_map_equals_the_single_process_map(images, tmp_path, monkeypatch):
    pytest.importorskip("ray")
    alone = build_map(images, tmp_path / "alone", MODEL, progress=False)
    on_ray = build_map_on_ray(images, tmp_path / "ray", MODEL, workers=2, progress=False)
    expected, got = alone.records(), on_ray.records()
    assert [r.key for r in got] == [r.key for r in expected]
    assert [[t.text for t in r.texts] for r in got] == [[t.text for t in r.texts] for r in expected]
    assert [r.pose for r in got] == [r.pose for r in expected]
    np.testing.assert_allclose(on_ray.descriptors(), alone.descriptors(), atol=1e-5)
    assert on_ray.fingerprint == alone.fingerprint
    on_ray.close()

    def fail(*args):
        raise AssertionError("an image was extracted again")

    monkeypatch.setattr(Extractor, "__call__", fail)
    assert len(build_map_on_ray(images, tmp_path / "ray", MODEL, progress=False)) == 4  # nothing left to do
    with pytest.raises(MapError, match="another configuration"):
        build_map_on_ray(images, tmp_path / "ray", ModelConfig(vpr_side=256), progress=False)


def test_bare_ray_flag_on_the_command_line_indexes_locally(images, tmp_path):
    pytest.importorskip("ray")
    from typer.testing import CliRunner

    from textinplace.cli import app

    common = ["--vpr-side", "320", "--det-side", "640"]
    alone = CliRunner().invoke(app, ["index", str(images), str(tmp_path / "alone"), *common])
    assert alone.exit_code == 0, alone.output
    for name, flags in (("last", ["--ray"]), ("before", ["--ray", "--workers", "1"])):  # as README writes it
        result = CliRunner().invoke(app, ["index", str(images), str(tmp_path / name), *common, *flags])
        assert result.exit_code == 0, result.output
        assert "4 images" in result.output
        np.testing.assert_allclose(
            MapStore.open(tmp_path / name).descriptors(), MapStore.open(tmp_path / "alone").descriptors(), atol=1e-5
        )


def test_without_ray_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"textinplace\[ray\]"):
        import_ray()
