"""BoQ and GeM shapes, the ResNet-50 layout, and checkpoint loading on state dicts built here."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from textinplace.backbones import effnet
from textinplace.backbones.effnet import CHANNELS, EffNetBackbone, _lite0, _lite0_session, exported_lite0_file
from textinplace.backbones.resnet50 import BOQ_PREFIXES, ResNet50Backbone
from textinplace.config import ModelConfig
from textinplace.vpr.aggregators import BoQ, gem
from textinplace.vpr.checkpoint import CheckpointError, load_checkpoint, save_checkpoint


def test_gem_is_unit_norm_and_checks_its_input():
    out = gem(torch.rand(2, 16, 5, 7))
    assert out.shape == (2, 16) and torch.allclose(out.norm(dim=1), torch.ones(2))
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        gem(torch.rand(16, 5))


def test_boq_resnet50_layout_gives_16384_unit_descriptors():
    boq = BoQ(in_channels=1024, proj_channels=512, num_queries=64, num_layers=2, row_dim=32).eval()
    with torch.no_grad():
        out = boq(torch.rand(2, 1024, 8, 10))
    assert out.shape == (2, 16384) and boq.output_dim == 16384
    assert torch.allclose(out.norm(dim=1), torch.ones(2), atol=1e-5)
    with pytest.raises(ValueError, match="1024"):
        boq(torch.rand(1, 512, 4, 4))


@pytest.mark.parametrize("size", [(360, 640), (427, 320)])
def test_effnet_features_in_onnxruntime_equal_torchs(size):
    backbone = EffNetBackbone(long_side=max(size))
    image = np.random.default_rng(0).integers(0, 255, size + (3,), dtype=np.uint8)
    fast = backbone.shared(image)[0]
    x = torch.from_numpy(backbone.network_input(image))
    assert np.array_equal(x.numpy(), ((image.astype(np.float32) - 127.0) / 128.0).transpose(2, 0, 1)[None])
    with torch.inference_mode():
        reference = _lite0().extract_features(x)
    assert fast.shape == reference.shape and reference.shape[:2] == (1, CHANNELS)
    assert torch.abs(fast - reference).max() <= 1e-4 * max(1.0, float(reference.abs().max()))
    assert backbone.describe([fast]).shape == (CHANNELS,)


def test_effnet_on_openvino_describes_a_place_as_onnxruntime_does():
    from scenes import draw_place

    images = [draw_place(place, 1) for place in range(3)]
    onnx_side, openvino_side = EffNetBackbone(long_side=320), EffNetBackbone(long_side=320, runtime="openvino")
    ours = np.stack([onnx_side.describe(onnx_side.shared(image)) for image in images])
    theirs = np.stack([openvino_side.describe(openvino_side.shared(image)) for image in images])
    assert ours.shape == theirs.shape == (3, CHANNELS)
    assert np.all((ours * theirs).sum(axis=1) > 0.98)  # bfloat16 on AMX / AVX-512 BF16, else float32
    assert np.array_equal(np.argmax(theirs @ ours.T, axis=1), np.arange(3))  # each place its own nearest
    with pytest.raises(ValueError, match="VPR runtime 'tensorrt'"):
        EffNetBackbone(runtime="tensorrt")
    assert ModelConfig(vpr_runtime="openvino").fingerprint() != ModelConfig().fingerprint()


def test_the_effnet_export_is_kept_in_the_cache_and_used_from_there(tmp_path, monkeypatch):
    monkeypatch.setenv("TEXTINPLACE_CACHE", str(tmp_path))
    image = np.random.default_rng(1).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    _lite0_session.cache_clear()
    try:
        exported = EffNetBackbone(long_side=128).shared(image)[0]  # exports and writes the file
        assert exported_lite0_file().parent == tmp_path and exported_lite0_file().is_file()
        _lite0_session.cache_clear()
        with monkeypatch.context() as no_export:
            no_export.setattr(effnet, "_export_lite0", lambda: pytest.fail("exported again despite the cache"))
            cached = EffNetBackbone(long_side=128).shared(image)[0]  # reads the file
        assert torch.equal(exported, cached)
        exported_lite0_file().write_bytes(b"not an onnx model")
        _lite0_session.cache_clear()
        assert torch.equal(EffNetBackbone(long_side=128).shared(image)[0], exported)  # a bad file: exported again
    finally:
        _lite0_session.cache_clear()  # later tests use the cache of their own environment


def test_resnet50_backbone_shapes():
    backbone = ResNet50Backbone(long_side=128)
    shared = backbone.shared(torch.randint(0, 255, (96, 128, 3), dtype=torch.uint8).numpy())
    assert shared[0].shape == (1, 256, 24, 32)  # stride 4, 256 channels
    assert backbone.describe(shared).shape == (16384,)


def boq_release_state_dict(backbone: ResNet50Backbone) -> dict[str, torch.Tensor]:
    """Our weights under the key names of the Bag-of-Queries resnet50_16384.pth file."""
    inverse = {new: old for old, new in BOQ_PREFIXES.items()}
    state = {}
    for name, part in backbone.parts().items():
        for key, value in part.state_dict().items():
            full = f"{name}.{key}"
            prefix = next(p for p in inverse if full.startswith(p))
            state[inverse[prefix] + full[len(prefix) :]] = value.clone()
    return state


def test_boq_release_and_dataparallel_checkpoints_load(tmp_path):
    source = ResNet50Backbone()
    torch.nn.init.normal_(source.vpr_branch.aggregator.fc.weight)
    released = tmp_path / "resnet50_16384.pth"
    torch.save(boq_release_state_dict(source), released)
    target = ResNet50Backbone()
    load_checkpoint(released, target, "boq")
    assert torch.equal(target.vpr_branch.aggregator.fc.weight, source.vpr_branch.aggregator.fc.weight)
    assert torch.equal(target.m1.conv1.weight, source.m1.conv1.weight)
    wrapped = tmp_path / "textinplace.pth"
    torch.save({"model_state_dict": {f"module.{k}": v for k, v in boq_release_state_dict(source).items()}}, wrapped)
    unwrapped = ResNet50Backbone()
    load_checkpoint(wrapped, unwrapped, "boq")
    for name, part in source.parts().items():  # every weight of the saved model, none left as initialised
        loaded = unwrapped.parts()[name].state_dict()
        assert all(torch.equal(loaded[k], v) for k, v in part.state_dict().items()), name
    assert not torch.equal(ResNet50Backbone().vpr_branch.aggregator.fc.weight, source.vpr_branch.aggregator.fc.weight)


def test_own_format_round_trip_and_refusals(tmp_path):
    source = ResNet50Backbone()
    path = save_checkpoint(tmp_path / "head.pt", source, "boq", {"data": "test"})
    assert load_checkpoint(path, ResNet50Backbone(), "boq") == {"data": "test"}
    with pytest.raises(CheckpointError, match="aggregator 'boq'"):
        load_checkpoint(path, ResNet50Backbone(aggregator="gem"), "gem")
    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in boq_release_state_dict(source).items() if "aggregator" not in k}, partial)
    with pytest.raises(CheckpointError, match="does not fit"):
        load_checkpoint(partial, ResNet50Backbone(), "boq")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(junk, ResNet50Backbone(), "boq")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt", ResNet50Backbone(), "boq")


def test_shipped_head_loads_by_name():
    """The shipped shared-backbone head (benchmarks/train_ie_tower.py --ship): a name, not a path."""
    from textinplace.api import Extractor
    from textinplace.config import WEIGHTS_DIR

    card = json.loads((WEIGHTS_DIR / "ppocr-boq-small-ietower.json").read_text())
    model = ModelConfig(backbone="ppocr", aggregator="boq", checkpoint="ppocr-boq-small-ietower")
    assert len(model.fingerprint()) == 16
    extractor = Extractor(model)
    assert extractor.descriptor_dim == card["head"]["dim"] * card["head"]["rows"] == 512
    descriptor = extractor(np.full((240, 320, 3), 128, np.uint8)).descriptor
    assert descriptor.shape == (512,) and abs(np.linalg.norm(descriptor) - 1) < 1e-5
