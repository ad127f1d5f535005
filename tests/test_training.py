"""Training the VPR branch: data sources -> classes, the feature cache, training, checkpoints, resuming.

Everything runs on drawn images in tmp_path with the effnet backbone at a small side (160 px), so the
whole file takes seconds; no real data is needed.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scenes import draw_place, write_two_floor_dataset

from textinplace.api import Extractor
from textinplace.backbones.effnet import EffNetBackbone
from textinplace.config import ModelConfig
from textinplace.datasets.layout import LayoutError, Pose
from textinplace.images import load_image
from textinplace.mapstore import MapStore
from textinplace.training import (
    FeatureCache,
    RetrievalSet,
    TrainConfig,
    gsv_cities_samples,
    pose_class,
    pose_samples,
    train,
    video_class,
    video_samples,
)
from textinplace.training import loop as training_loop
from textinplace.training.cache import image_key
from textinplace.training.heads import trainable_backbone
from textinplace.training.sampler import epoch_batches
from textinplace.vpr.checkpoint import load_checkpoint
from textinplace.vpr.heads import build_branch

SMALL = ModelConfig(backbone="effnet", aggregator="boq", vpr_side=160)


def write_videos(root: Path, places: int = 4, frames: int = 8) -> Path:
    """``root/p<k>_frame_<n>.jpg``: one short video per drawn place, the camera drifting a few pixels per frame."""
    root.mkdir(parents=True, exist_ok=True)
    for place in range(places):
        for frame in range(1, frames + 1):
            image = draw_place(place, 1, jitter=3 * frame, size=(200, 150))
            Image.fromarray(image).save(root / f"p{place}_frame_{frame:06d}.jpg", quality=90)
    return root


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Torch with 2 threads on a busy 2-core machine is ~30x slower than with one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> Path:
    return write_videos(tmp_path_factory.mktemp("videos"))


@pytest.fixture(scope="module")
def val_dir(tmp_path_factory) -> Path:
    return write_two_floor_dataset(tmp_path_factory.mktemp("val"), places=2)


def config_for(tmp_path: Path, videos: Path, **overrides) -> TrainConfig:
    settings = dict(
        source="videos",
        data=str(videos),
        window=4,
        out_dir=str(tmp_path / "run"),
        cache_dir=str(tmp_path.parent / "features"),
        model=SMALL,
        head="native",
        augmentations=1,
        places_per_batch=4,
        epochs=2,
        lr=1e-3,
        seed=0,
        progress=False,
        device="cpu",
    )
    settings.update(overrides)
    return TrainConfig(**settings)


def test_pose_class_cosplace_cells():
    assert pose_class(Pose(0.5, 3.9, 2, 29.0)) == (2, 0, 1, 0)
    assert pose_class(Pose(-0.1, 4.0, 0, 30.0)) == (0, -1, 2, 1)
    assert pose_class(Pose(1.0, 1.0, 0, -10.0)) == (0, 0, 0, 11)  # headings wrap to [0, 360)
    assert pose_class(Pose(1.0, 1.0, 0, None)) == pose_class(Pose(1.0, 1.0, 0, 0.0))
    assert pose_class(Pose(1.0, 1.0, 0, 10.0), heading_deg=3.0)[3] == 3


def test_pose_samples_from_folder_and_csv(tmp_path):
    folder = write_two_floor_dataset(tmp_path / "layout", places=3)
    samples = pose_samples(folder, min_images=2)  # each (floor, place) is seen once per side
    assert samples.summary() == {"images": 12, "classes": 6}
    assert len(pose_samples(folder, floors=(2,), min_images=2).classes) == 3
    with pytest.raises(LayoutError, match="min_images"):
        pose_samples(folder, min_images=4)
    rows = [
        ("a.jpg", 0.5, 0.5, 10.0, 1),
        ("b.jpg", 1.5, 0.2, 20.0, 1),
        ("c.jpg", 2.5, 0.5, 10.0, 1),
        ("d.jpg", 0.5, 0.5, 10.0, 2),
    ]
    for name, *_ in rows:
        Image.fromarray(draw_place(0, 1, size=(200, 150))).save(tmp_path / name)
    with open(tmp_path / "poses.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["path", "x", "y", "heading", "floor"])
        writer.writerows(rows)
    samples = pose_samples(tmp_path / "poses.csv", min_images=1)
    assert samples.labels.tolist() == [0, 0, 1, 2]  # a and b share a 2 m cell; d is on another floor


def test_pose_samples_over_buildings_never_share_a_class(tmp_path):
    first = write_two_floor_dataset(tmp_path / "set" / "b0000", places=3)
    second = write_two_floor_dataset(tmp_path / "set" / "b0001", places=2)  # same poses as first's places 0, 1
    both = pose_samples([first, second], min_images=2)
    assert both.summary() == {"images": 20, "classes": 10}
    assert {c[0] for c in both.classes} == {0, 1} and len(both.classes) == len(set(both.classes))
    for building in (first, second):
        (building / "meta.json").write_text("{}")
    (tmp_path / "set" / "trainset.json").write_text("{}")
    from_root = pose_samples(tmp_path / "set", min_images=2)
    assert from_root.classes == both.classes and from_root.paths == both.paths


def test_video_windows_make_classes(tmp_path, videos):
    assert video_class("processed_frames/floor3/f03_hall_frame_000005.jpg", 5) == ("floor3/f03_hall", 0)
    assert video_class("processed_frames/floor3/f03_hall_frame_000006.jpg", 5) == ("floor3/f03_hall", 1)
    samples = video_samples(videos, window=4)
    assert samples.summary() == {"images": 32, "classes": 8}
    assert all(np.bincount(samples.labels) == 4)
    assert video_samples(videos, window=3, min_images=3).num_classes == 8  # frames 7-8 (2 images): dropped
    with open(tmp_path / "dataset.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["image_path", "label", "split"])
        writer.writerows((f"{videos.name}/{p.name}", f"floor{p.name[1]}", "gallery") for p in sorted(videos.iterdir()))
    (tmp_path / videos.name).symlink_to(videos)
    assert video_samples(tmp_path / "dataset.csv", labels=("floor0", "floor2"), window=4).num_classes == 4


def test_gsv_cities_layout(tmp_path):
    (tmp_path / "Dataframes").mkdir()
    (tmp_path / "Images" / "Lund").mkdir(parents=True)
    rows = [(7, 2019, 3, 90, "Lund", 55.7, 13.19, "abc"), (7, 2020, 11, 270, "Lund", 55.7, 13.19, "def")]
    with open(tmp_path / "Dataframes" / "Lund.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["place_id", "year", "month", "northdeg", "city_id", "lat", "lon", "panoid"])
        writer.writerows(rows)
    for name in ("Lund_0000007_2019_03_090_55.7_13.19_abc.jpg", "Lund_0000007_2020_11_270_55.7_13.19_def.jpg"):
        Image.fromarray(draw_place(0, 1, size=(200, 150))).save(tmp_path / "Images" / "Lund" / name)
    assert gsv_cities_samples(tmp_path, min_images=2).summary() == {"images": 2, "classes": 1}
    with pytest.raises(LayoutError, match="no such city"):
        gsv_cities_samples(tmp_path, cities=("Oslo",))


def test_batches_are_p_places_of_k_images():
    labels = np.repeat(np.arange(5), 3)
    batches = epoch_batches(labels, 4, 4, 3, 4, np.random.default_rng(0))
    for batch in batches:
        assert len(batch.images) == 16 and set(np.bincount(batch.labels, minlength=5)) <= {0, 4}
        assert batch.copies.max() < 3 and (labels[batch.images] == batch.labels).all()


def test_feature_cache_copy0_is_what_the_extractor_sees(tmp_path, videos, monkeypatch):
    backbone = trainable_backbone(config_for(tmp_path, videos))
    cache = FeatureCache(tmp_path / "cache", backbone, SMALL)
    paths = sorted(videos.iterdir())[:3]
    cache.ensure(paths, 2, progress=False)
    assert len(list(cache.dir.glob("*.npy"))) == 6
    expected = backbone.shared(load_image(paths[0]))[-1][0].numpy()
    np.testing.assert_allclose(cache.load(paths[0], 0), expected, rtol=1e-2, atol=1e-2)
    assert not np.allclose(cache.load(paths[0], 1), cache.load(paths[0], 0), atol=1e-2)  # augmented copy
    monkeypatch.setattr(FeatureCache, "compute", lambda *a: pytest.fail("recomputed a cached copy"))
    again = FeatureCache(tmp_path / "cache", backbone, SMALL)
    again.ensure(paths, 2, progress=False)
    assert again.batch(paths, [0, 1, 0]).shape == (3, *expected.shape)


def test_feature_cache_keys_are_the_image_content(tmp_path, videos, monkeypatch):
    original = sorted(videos.iterdir())[0]
    copy = tmp_path / "elsewhere" / original.name
    copy.parent.mkdir()
    copy.write_bytes(original.read_bytes())
    os.utime(copy, ns=(original.stat().st_mtime_ns + 10**9,) * 2)
    assert image_key(copy) == image_key(original)
    changed = tmp_path / "changed.jpg"
    data = bytearray(original.read_bytes())
    data[len(data) // 2] ^= 1
    changed.write_bytes(bytes(data))
    assert image_key(changed) != image_key(original)

    backbone = trainable_backbone(config_for(tmp_path, videos))
    FeatureCache(tmp_path / "cache", backbone, SMALL).ensure([original], 2, progress=False)
    monkeypatch.setattr(FeatureCache, "compute", lambda *a: pytest.fail("recomputed the copy's features"))
    FeatureCache(tmp_path / "cache", backbone, SMALL).ensure([copy], 2, progress=False)


def test_train_writes_a_checkpoint_the_extractor_loads(tmp_path, videos, val_dir):
    config = config_for(tmp_path, videos, val_dir=str(val_dir), epochs=1, iterations_per_epoch=1)
    best = train(config)
    card = load_checkpoint(best, trainable_backbone(config), "boq")
    assert card["data"] == {"source": "videos", "data": str(videos), "images": 32, "classes": 8}
    assert card["settings"]["head"] == "native" and set(card["results"]["val"]) == {"R@1", "R@5", "R@10"}

    extractor = Extractor(replace(SMALL, checkpoint=str(best)))
    trained = trainable_backbone(replace(config, model=replace(SMALL, checkpoint=str(best))))
    image = load_image(sorted(videos.iterdir())[0])
    np.testing.assert_allclose(
        extractor(image).descriptor, trained.describe(trained.shared(image)), rtol=1e-5, atol=1e-6
    )
    untrained = trainable_backbone(config)
    assert not np.allclose(extractor(image).descriptor, untrained.describe(untrained.shared(image)), atol=1e-4)


def test_training_reduces_the_loss(tmp_path, videos):
    config = config_for(tmp_path, videos, head="linear", head_dim=64, epochs=3, iterations_per_epoch=3)
    train(config)
    history = [json.loads(line) for line in (tmp_path / "run" / "history.jsonl").open()]
    assert len(history) == 3 and all(np.isfinite(h["loss"]) for h in history)
    assert history[-1]["loss"] < history[0]["loss"]


@pytest.mark.parametrize("head", ["boq", "linear", "conv"])
def test_light_heads_train_and_reload(tmp_path, videos, head):
    config = config_for(tmp_path, videos, head=head, head_dim=64, epochs=1, iterations_per_epoch=1)
    best = train(config)
    card = load_checkpoint(best, trainable_backbone(config), head)
    assert card["head"]["kind"] == head and card["head"]["in_channels"] == 1280

    model = replace(SMALL, aggregator=head, checkpoint=str(best))  # index / eval / localize load it by path
    extractor = Extractor(model)
    trained = trainable_backbone(replace(config, model=model))
    image = load_image(sorted(videos.iterdir())[0])
    descriptor = extractor(image).descriptor
    assert descriptor.shape == (extractor.descriptor_dim,) and extractor.descriptor_dim == trained.descriptor_dim
    np.testing.assert_allclose(descriptor, trained.describe(trained.shared(image)), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="needs trained weights"):
        Extractor(replace(SMALL, aggregator=head))


def test_resume_continues_where_it_stopped(tmp_path, videos, monkeypatch):
    whole = config_for(tmp_path / "a", videos, head="linear", head_dim=64, epochs=2, iterations_per_epoch=2)
    train(whole)
    reference = torch.load(tmp_path / "a" / "run" / "state.pt", weights_only=True)

    interrupted = replace(whole, out_dir=str(tmp_path / "b" / "run"))
    calls = []

    def stop_in_second_epoch(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return epoch_batches(*args, **kwargs)

    monkeypatch.setattr(training_loop, "epoch_batches", stop_in_second_epoch)
    with pytest.raises(KeyboardInterrupt):
        train(interrupted)
    assert torch.load(tmp_path / "b" / "run" / "state.pt", weights_only=True)["epoch"] == 1
    monkeypatch.setattr(training_loop, "epoch_batches", epoch_batches)
    train(interrupted)
    resumed = torch.load(tmp_path / "b" / "run" / "state.pt", weights_only=True)
    assert resumed["epoch"] == 2 and resumed["history"][1]["loss"] == pytest.approx(reference["history"][1]["loss"])
    for key, value in reference["branch"].items():
        torch.testing.assert_close(resumed["branch"][key], value)
    assert resumed["optimizer"]["state"].keys() == reference["optimizer"]["state"].keys()

    with pytest.raises(ValueError, match="lr"):
        train(replace(interrupted, lr=5e-5))


def test_early_stopping_on_a_flat_validation(tmp_path, videos, val_dir):
    config = config_for(
        tmp_path,
        videos,
        model=replace(SMALL, aggregator="gem"),
        val_dir=str(val_dir),
        epochs=6,
        patience=2,
        iterations_per_epoch=1,
        lr=1e-6,
    )
    train(config)
    history = [json.loads(line) for line in (tmp_path / "run" / "history.jsonl").open()]
    assert [h["epoch"] for h in history] == [0, 1, 2]  # the untrained head stays best; 2 epochs stop it
    assert load_checkpoint(tmp_path / "run" / "best.pt", trainable_backbone(config), "gem")["results"]["epoch"] == 0


def test_retrieval_set_counts_like_evaluate(tmp_path, val_dir):
    from textinplace.config import Config
    from textinplace.evaluation.run import evaluate

    model = replace(SMALL, aggregator="gem")
    config = config_for(tmp_path, val_dir, model=model)
    backbone = trainable_backbone(config)
    fast = RetrievalSet(val_dir, FeatureCache(tmp_path / "cache", backbone, model), progress=False)
    report = evaluate(val_dir, Config(model=model), cache_dir=tmp_path / "eval", progress=False)
    assert fast.recall(backbone.vpr_branch) == report["results"]["all"]["vpr"]


def test_train_command_end_to_end(tmp_path, videos, val_dir):
    """`textinplace train` -> a checkpoint that `textinplace eval` loads (a small BoQ head, one epoch)."""
    from typer.testing import CliRunner

    from textinplace.cli import app

    runner = CliRunner()
    out = tmp_path / "run"
    trained = runner.invoke(
        app,
        [
            "--threads",
            "1",
            "train",
            str(videos),
            "--out",
            str(out),
            "--source",
            "videos",
            "--window",
            "4",
            "--backbone",
            "effnet",
            "--head",
            "boq",
            "--head-dim",
            "64",
            "--boq-rows",
            "2",
            "--places",
            "4",
            "--augmentations",
            "0",
            "--epochs",
            "1",
            "--val-dir",
            str(val_dir),
        ],
    )
    assert trained.exit_code == 0, trained.output
    assert (out / "best.pt").is_file() and "best checkpoint" in trained.output
    evaluated = runner.invoke(
        app,
        [
            "eval",
            str(val_dir),
            "--backbone",
            "effnet",
            "--aggregator",
            "boq",
            "--checkpoint",
            str(out / "best.pt"),
            "--json",
            str(tmp_path / "eval.json"),
            "--cache",
            str(tmp_path / "maps"),
        ],
    )
    assert evaluated.exit_code == 0, evaluated.output
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["results"]["all"]["num_queries"] > 0
    model = ModelConfig.from_dict(report["config"]["model"])
    assert model.checkpoint == str(out / "best.pt")  # and its bytes are in the maps' fingerprint:
    assert model.fingerprint() != replace(model, checkpoint=None).fingerprint()
    store = MapStore.open(tmp_path / "maps" / f"database-{model.fingerprint()}")
    assert store.descriptor_dim == 64 * 2  # the trained head's descriptors (BoQ, 2 rows of 64), not effnet's own
    saved = torch.load(out / "best.pt", map_location="cpu", weights_only=True)
    by_hand = EffNetBackbone("boq")  # the saved head and weights put in place here, not by load_checkpoint
    by_hand.vpr_branch = build_branch(saved["card"]["head"])
    by_hand.vpr_branch.load_state_dict({k.removeprefix("vpr_branch."): v for k, v in saved["state_dict"].items()})
    record = store.records()[0]
    expected = by_hand.describe(by_hand.shared(load_image(record.path)))
    np.testing.assert_allclose(store.descriptors()[0], expected, atol=1e-5)
