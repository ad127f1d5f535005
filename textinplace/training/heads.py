"""The VPR branch that gets trained, and the backbone (frozen M1) it sits on.

``native`` heads are the backbone's own branch (what :func:`textinplace.backbones.build_backbone` builds
for ``gem`` or ``boq``), so their checkpoints load in :class:`~textinplace.api.Extractor` as they are.
The other heads are lighter alternatives over M1's last map; their checkpoints carry the head's spec in
``card["head"]``, from which :func:`build_branch` rebuilds the module.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from textinplace.backbones.base import Backbone
from textinplace.config import ModelConfig
from textinplace.training.config import TrainConfig
from textinplace.vpr.aggregators import BoQ, GeM
from textinplace.vpr.branch import VPRBranch


def _identity_init(weight: torch.Tensor, bias: torch.Tensor) -> None:
    """A square projection starts as the identity, so the head starts as plain GeM."""
    with torch.no_grad():
        weight.zero_()
        weight.view(weight.shape[0], -1).fill_diagonal_(1.0)
        bias.zero_()


class GeMLinear(nn.Module):
    """GeM, then a learnt linear projection (a whitening): (B, C, H, W) -> (B, dim), unit L2 norm.

    With dim == C the projection starts as the identity (the head starts as training-free GeM).
    """

    def __init__(self, in_channels: int, dim: int):
        super().__init__()
        self.gem = GeM(p=3.0)
        self.fc = nn.Linear(in_channels, dim)
        if dim == in_channels:
            _identity_init(self.fc.weight, self.fc.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.fc(self.gem(features)), p=2, dim=-1)


def build_branch(spec: dict[str, Any]) -> VPRBranch:
    """A non-native head from its spec ``{"kind": "boq" | "linear" | "conv", "in_channels", "dim", ...}``.

    ``boq``: BoQ(in_channels -> dim, ``queries`` per block, ``layers`` blocks, ``rows``): dim * rows.
    ``linear``: :class:`GeMLinear`, dim. ``conv``: 1x1 conv to dim + ReLU, then GeM: dim. A square
    projection (dim == in_channels) starts as the identity: the head starts as plain GeM.
    """
    kind, channels, dim = spec["kind"], int(spec["in_channels"]), int(spec["dim"])
    if kind == "boq":
        sizes = {"num_queries": int(spec["queries"]), "num_layers": int(spec["layers"]), "row_dim": int(spec["rows"])}
        boq = BoQ(channels, dim, **sizes)
        return VPRBranch(boq, boq.output_dim)
    if kind == "linear":
        return VPRBranch(GeMLinear(channels, dim), dim)
    if kind == "conv":
        conv = nn.Conv2d(channels, dim, 1)
        if dim == channels:
            _identity_init(conv.weight, conv.bias)
        return VPRBranch(GeM(p=3.0), dim, trunk=nn.Sequential(conv, nn.ReLU()))
    raise ValueError(f"unknown head '{kind}'; choose native, boq, linear or conv")


def m1_channels(backbone: str) -> int:
    """Channels of M1's map that the VPR branch reads (no trunk in between)."""
    if backbone == "ppocr":
        from textinplace.text.spotter import STAGE_CHANNELS

        return STAGE_CHANNELS[-1]
    if backbone == "effnet":
        from textinplace.backbones.effnet import CHANNELS

        return CHANNELS
    raise ValueError(f"backbone '{backbone}' has a trainable trunk; train it with head=native")


def head_spec(config: TrainConfig) -> dict[str, Any] | None:
    """The spec of ``config``'s head for :func:`build_branch`, or None for the native one."""
    if config.head == "native":
        return None
    channels = m1_channels(config.model.backbone)
    spec: dict[str, Any] = {"kind": config.head, "in_channels": channels, "dim": config.head_dim or channels}
    if config.head == "boq":
        spec.update(queries=config.boq_queries, layers=config.boq_layers, rows=config.boq_rows)
    return spec


def aggregator_name(config: TrainConfig) -> str:
    """The aggregator name a checkpoint of ``config`` records: ``model.aggregator`` or the head's kind."""
    return config.model.aggregator if config.head == "native" else config.head


def _bare_backbone(model: ModelConfig) -> Backbone:
    """``model``'s backbone with an untrained native branch (build_backbone refuses an untrained boq)."""
    from textinplace.text.spotter import PPOCRDetector

    if model.backbone == "ppocr":
        from textinplace.backbones.ppocr import PPOCRBackbone

        detector = PPOCRDetector(model.det_side, model.det_thresh, model.det_box_thresh, model.det_unclip_ratio)
        return PPOCRBackbone(detector, model.aggregator)
    if model.backbone == "effnet":
        from textinplace.backbones.effnet import EffNetBackbone

        return EffNetBackbone(model.aggregator, model.vpr_side)
    if model.backbone == "resnet50":
        from textinplace.backbones.resnet50 import ResNet50Backbone

        if not model.checkpoint:
            raise ValueError("backbone resnet50 has no offline ImageNet weights: set model.checkpoint to start from")
        return ResNet50Backbone(model.aggregator, model.vpr_side)
    raise ValueError(f"unknown backbone '{model.backbone}'; choose ppocr, effnet or resnet50")


def trainable_backbone(config: TrainConfig) -> Backbone:
    """The backbone of ``config.model`` carrying the head to train, initialised from ``model.checkpoint`` if set."""
    from textinplace.vpr.checkpoint import load_checkpoint

    backbone = _bare_backbone(config.model)
    spec = head_spec(config)
    if spec is not None:
        backbone.vpr_branch = build_branch(spec)
    if config.model.checkpoint:
        load_checkpoint(config.model.checkpoint, backbone, aggregator_name(config))
    return backbone
