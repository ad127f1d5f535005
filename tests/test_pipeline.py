"""End to end on drawn scenes: places on two floors that differ only by their door numbers."""

from __future__ import annotations

import json
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scenes import draw_place, write_two_floor_dataset
from typer.testing import CliRunner

from textinplace.api import Extractor, Localizer, build_map, image_entries, index_images
from textinplace.cli import app
from textinplace.config import Config, IndexConfig, ModelConfig, RerankConfig
from textinplace.datasets.layout import Pose, format_name
from textinplace.evaluation.report import write_report
from textinplace.evaluation.run import evaluate
from textinplace.images import ImageLoadError
from textinplace.mapstore import MapError, MapStore
from textinplace.text.spotter import TextSpotter

runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_two_floor_dataset(tmp_path_factory.mktemp("two_floors"))


@pytest.fixture(scope="module")
def effnet_result(dataset):
    return evaluate(dataset, Config(ModelConfig(backbone="effnet")), recall_values=(1, 5), progress=False)


def test_vpr_alone_confuses_floors_and_reranking_fixes_it(effnet_result):
    overall = effnet_result["results"]["all"]
    assert overall["vpr"]["R@1"] <= 70.0  # the twin place on the other floor looks the same
    assert overall["rerank"]["R@1"] == 100.0
    assert effnet_result["queries_with_text"] == 6
    assert set(effnet_result["latency_ms"]) == {"extraction", "retrieval", "sts", "rerank"}
    assert set(effnet_result["results"]) == {"all", "floor 1", "floor 2"}


def test_second_evaluation_reuses_both_maps(dataset, effnet_result, monkeypatch):
    def fail(*args):
        raise AssertionError("an image was extracted again")

    monkeypatch.setattr(Extractor, "__call__", fail)
    again = evaluate(dataset, Config(ModelConfig(backbone="effnet"), RerankConfig(score="fuzzy")), progress=False)
    assert again["results"]["all"]["rerank"]["R@1"] == 100.0


def test_another_vpr_head_takes_the_texts_over(dataset, effnet_result, monkeypatch):
    def fail(*args):
        raise AssertionError("the text pass ran again")

    monkeypatch.setattr(TextSpotter, "read_lines", fail)
    other_head = evaluate(dataset, Config(ModelConfig(backbone="effnet", vpr_side=320)), progress=False)
    assert other_head["per_query"][0]["query_texts"] == effnet_result["per_query"][0]["query_texts"]
    assert other_head["queries_with_text"] == effnet_result["queries_with_text"]
    assert other_head["latency_ms"]["sts"] == effnet_result["latency_ms"]["sts"]
    with pytest.raises(AssertionError, match="text pass"):  # other text settings read anew
        evaluate(dataset, Config(ModelConfig(backbone="effnet", det_side=640)), progress=False)


def test_another_index_reuses_the_cached_maps_and_small_maps_search_flat(dataset, effnet_result, monkeypatch):
    def fail(*args):
        raise AssertionError("an image was extracted again")

    monkeypatch.setattr(Extractor, "__call__", fail)
    with pytest.warns(UserWarning, match="fewer than the 1000 the ivfpq quantisers need"):
        config = Config(ModelConfig(backbone="effnet"), index=IndexConfig(kind="ivfpq"))
        other = evaluate(dataset, config, recall_values=(1, 5), progress=False)
    assert other["results"] == effnet_result["results"]
    fingerprint = ModelConfig(backbone="effnet").fingerprint()
    copies = [p.name for p in (dataset / ".textinplace").glob(f"database-{fingerprint}-ivfpq*")]
    assert len(copies) == 1 and MapStore.open(dataset / ".textinplace" / copies[0]).index.config.kind == "ivfpq"


def test_ivfpq_past_min_train_searches_its_codes_and_finds_what_flat_finds(tmp_path):
    """262 drawn places (131 on each floor), past ``min_train``: the ivfpq copy of the map is trained and
    searched (no fallback to exact search), and its recall stays within a few points of flat's. Small
    views with their plates painted over: VPR alone, the text pass finds nothing to read (seconds, not a minute)."""
    root = tmp_path / "many"
    for side, jitter, places in (("database", 0, 131), ("queries", 6, 10)):
        (root / side).mkdir(parents=True)
        for floor in (1, 2):
            for place in range(places):
                image = draw_place(place, floor, jitter, size=(320, 240))
                image[30:115, 240:] = image[20, 20]
                name = format_name(Pose(30.0 * place, 0.0, floor, 0.0), f"f{floor}p{place}")
                Image.fromarray(image).save(root / side / name, quality=90)
    model = ModelConfig(backbone="effnet", vpr_side=160, det_side=64)
    flat = evaluate(root, Config(model), recall_values=(1, 5), progress=False)
    index = IndexConfig(kind="ivfpq", code_bytes=8, min_train=256, nlist=8, opq_iterations=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "fewer than the 256 the ivfpq quantisers need; searching exactly"
        ivfpq = evaluate(root, Config(model, index=index), recall_values=(1, 5), progress=False)
    (copy,) = (root / ".textinplace").glob(f"database-{model.fingerprint()}-ivfpq*")
    store = MapStore.open(copy)
    assert store.index.trained and store.index.index.ntotal == 262
    same = np.mean([a["vpr_top1"] == b["vpr_top1"] for a, b in zip(flat["per_query"], ivfpq["per_query"])])
    assert same >= 0.9, same
    for k in ("R@1", "R@5"):
        assert abs(ivfpq["results"]["all"]["vpr"][k] - flat["results"]["all"]["vpr"][k]) <= 5.0


def test_map_convert_command(dataset, effnet_result, tmp_path):
    fingerprint = ModelConfig(backbone="effnet").fingerprint()
    map_dir = tmp_path / "map"
    shutil.copytree(dataset / ".textinplace" / f"database-{fingerprint}", map_dir)
    result = runner.invoke(app, ["map", "convert", str(map_dir), "--index", "hnsw", "--code-bytes", "16"])
    assert result.exit_code == 0, result.output
    store = MapStore.open(map_dir)
    assert store.index.config == IndexConfig(kind="hnsw", code_bytes=16) and len(store) == 6
    result = runner.invoke(app, ["map", "convert", str(map_dir), "--index", "pq"])
    assert result.exit_code == 2 and "choose flat, ivfpq or hnsw" in result.output
    result = runner.invoke(app, ["index", str(dataset / "database"), str(map_dir), "--index", "flat"])
    assert result.exit_code == 2 and "map convert" in result.output


def test_shared_backbone_feeds_both_branches():
    extractor = Extractor(ModelConfig(backbone="ppocr"))
    image = draw_place(1, 4)
    extraction = extractor(image)
    assert extraction.descriptor.shape == (384,) and abs(np.linalg.norm(extraction.descriptor) - 1) < 1e-5
    assert [t.text for t in extraction.texts] == ["402"]
    assert [t.text for t in extractor.spotter.spot(image)] == ["402"]  # same as the detector run on its own


def test_index_localize_and_eval_commands(dataset, tmp_path):
    map_dir = tmp_path / "map"
    result = runner.invoke(app, ["index", str(dataset / "database"), str(map_dir), "--backbone", "effnet"])
    assert result.exit_code == 0, result.output
    query = next((dataset / "queries").glob("@30.00@0.00@2@*"))
    result = runner.invoke(app, ["localize", str(map_dir), str(query), "--json", "--top", "3"])
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output)[0]
    assert answer["query_texts"] == ["202"]
    best = answer["candidates"][0]
    assert (best["floor"], best["x"], best["matched_texts"]) == (2, 30.0, ["202"])
    report = tmp_path / "r.json"
    result = runner.invoke(
        app,
        [
            "eval",
            str(dataset),
            "--backbone",
            "effnet",
            "--recall",
            "1,5",
            "--json",
            str(report),
            "--cache",
            str(tmp_path / "cache"),
        ],
    )
    assert result.exit_code == 0, result.output
    written = json.loads(report.read_text())
    assert {"num_queries", "num_database", "config", "results", "latency_ms"} <= set(written)
    assert written["results"]["all"]["rerank"] == {"R@1": 100.0, "R@5": 100.0}
    assert "floor 2" in result.output and "latency per query" in result.output


def test_map_of_another_configuration_is_refused(dataset, tmp_path):
    build_map(dataset / "database", tmp_path / "map", ModelConfig(backbone="effnet"), progress=False)
    result = runner.invoke(app, ["index", str(dataset / "database"), str(tmp_path / "map"), "--backbone", "ppocr"])
    assert result.exit_code == 2 and "another configuration" in result.output
    with pytest.raises(MapError):
        build_map(dataset / "database", tmp_path / "map", ModelConfig(backbone="ppocr"), progress=False)


def test_indexing_resumes_and_bad_images_leave_a_consistent_map(dataset, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(dataset / "database", images)
    broken = images / format_name(Pose(90.0, 0.0, 1, 0.0), "broken")
    broken.write_bytes(b"\xff\xd8\xff\xe0 truncated")
    model = ModelConfig(backbone="effnet")
    with pytest.raises(ImageLoadError, match="broken"):
        build_map(images, tmp_path / "map", model, progress=False)
    kept = len(MapStore.open(tmp_path / "map"))  # what was done before the bad file is kept
    with pytest.warns(UserWarning, match="broken"):
        store = build_map(images, tmp_path / "map", model, skip_bad=True, progress=False)
    assert len(store) == 6 >= kept
    Image.fromarray(draw_place(0, 3)).save(images / format_name(Pose(0.0, 0.0, 3, 0.0), "f3p0"))
    broken.unlink()
    assert len(build_map(images, tmp_path / "map", model, progress=False)) == 7
    localizer = Localizer(tmp_path / "map", RerankConfig(top_k=10))
    assert localizer.localize(draw_place(0, 3), top=1).candidates[0].pose.floor == 3


@pytest.mark.parametrize("backbone", ["effnet", "ppocr"])
def test_branches_side_by_side_give_the_serial_extraction(backbone):
    image = draw_place(1, 2)
    together, serial = (Extractor(ModelConfig(backbone=backbone), side_by_side=s)(image) for s in (True, False))
    assert [t.text for t in together.texts] == [t.text for t in serial.texts] and together.texts
    np.testing.assert_allclose(together.descriptor, serial.descriptor, atol=1e-6)
    assert set(together.seconds) == set(serial.seconds) == {"extraction", "sts"}


def test_parallel_indexing_makes_the_serial_map(dataset, tmp_path):
    images = tmp_path / "images"
    shutil.copytree(dataset / "database", images)
    (images / format_name(Pose(90.0, 0.0, 1, 0.0), "broken")).write_bytes(b"\xff\xd8\xff\xe0 truncated")
    extractor = Extractor(ModelConfig(backbone="effnet"))
    entries = image_entries(images)
    stores = {}
    for workers in (1, 2):
        store = MapStore.create(tmp_path / f"map{workers}", extractor.model, extractor.descriptor_dim)
        with pytest.raises(ImageLoadError, match="broken"):
            index_images(store, extractor, entries, progress=False, workers=workers)
        with pytest.warns(UserWarning, match="broken"):
            skipped = index_images(store, extractor, entries, skip_bad=True, progress=False, workers=workers)
        assert [Path(s).name for s in skipped] == [e.path.name for e in entries if "broken" in e.key]
        stores[workers] = store
    serial, parallel = (stores[w].records() for w in (1, 2))
    assert [r.key for r in parallel] == [r.key for r in serial] and len(serial) == 6
    assert [r.texts for r in parallel] == [r.texts for r in serial]
    np.testing.assert_allclose(stores[2].descriptors(), stores[1].descriptors(), atol=1e-5)


def test_a_map_read_with_the_detector_on_openvino_answers_as_onnxruntimes(dataset, tmp_path):
    map_dir = tmp_path / "map"
    result = runner.invoke(app, ["index", str(dataset / "database"), str(map_dir), "--det-runtime", "openvino"])
    assert result.exit_code == 0, result.output
    store = MapStore.open(map_dir)
    assert store.model.det_runtime == "openvino"
    assert store.fingerprint != ModelConfig(det_runtime="onnxruntime").fingerprint()  # texts read otherwise
    store.close()
    query = next((dataset / "queries").glob("@30.00@0.00@2@*"))
    answer = json.loads(runner.invoke(app, ["localize", str(map_dir), str(query), "--json", "--top", "3"]).output)[0]
    assert answer["query_texts"] == ["202"]  # the query is read with the map's runtime
    assert (answer["candidates"][0]["floor"], answer["candidates"][0]["x"]) == (2, 30.0)
    bad = runner.invoke(app, ["index", str(dataset / "database"), str(tmp_path / "m2"), "--det-runtime", "tensorrt"])
    assert bad.exit_code == 2 and "--det-runtime" in bad.output and "openvino" in bad.output


def test_bad_folders_and_names_get_clear_messages(dataset, tmp_path):
    (tmp_path / "empty").mkdir()
    result = runner.invoke(app, ["index", str(tmp_path / "empty"), str(tmp_path / "map")])
    assert result.exit_code == 2 and "no images found" in result.output
    (tmp_path / "unnamed").mkdir()
    Image.fromarray(draw_place(0, 1)).save(tmp_path / "unnamed" / "frame_0001.jpg")
    result = runner.invoke(app, ["index", str(tmp_path / "unnamed"), str(tmp_path / "map")])
    assert result.exit_code == 2 and "frame_0001.jpg" in result.output and "no coordinates" in result.output
    assert not (tmp_path / "map").exists()
    result = runner.invoke(app, ["eval", str(tmp_path / "unnamed")])
    assert result.exit_code == 2 and "database/" in result.output
    result = runner.invoke(app, ["index", str(dataset / "database"), str(tmp_path / "m2"), "--backbone", "resnet50"])
    assert result.exit_code == 2 and "checkpoint" in result.output


def test_report_shows_in_a_headless_browser(effnet_result, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium is not installed (./run.sh setup installs it)")
    page = write_report(effnet_result, tmp_path / "report.html")
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--no-first-run",
        f"--user-data-dir={tmp_path / 'profile'}",
    ]
    dom = subprocess.run([chromium, *flags, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert 'id="examples"' in dom.stdout and "re-ranked top-1" in dom.stdout
    assert dom.stdout.count("data:image/jpeg;base64") == 3 * 6  # query, VPR top-1, re-ranked top-1 per query
    shot = tmp_path / "shot.png"
    subprocess.run(
        [chromium, *flags, f"--screenshot={shot}", "--window-size=1000,1400", page.as_uri()],
        capture_output=True,
        timeout=120,
        check=True,
    )
    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.std() > 10  # the page rendered: text, tables and pictures, not a blank sheet


def test_thread_setting_reaches_both_runtimes(monkeypatch):
    from textinplace.config import num_threads

    before = torch.get_num_threads()
    monkeypatch.setenv("TEXTINPLACE_THREADS", "1")
    assert num_threads() == 1
    Extractor(ModelConfig(backbone="ppocr"))
    assert torch.get_num_threads() == 1
    torch.set_num_threads(before)
    monkeypatch.setenv("TEXTINPLACE_THREADS", "two")
    with pytest.raises(ValueError, match="TEXTINPLACE_THREADS"):
        num_threads()
    monkeypatch.delenv("TEXTINPLACE_THREADS")
    assert num_threads() >= 1
