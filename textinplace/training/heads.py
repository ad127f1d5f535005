"""The VPR branch that gets trained, and the backbone (frozen M1) it sits on.

``native`` heads are the backbone's own branch (what :func:`textinplace.backbones.build_backbone` builds
for ``gem`` or ``boq``), so their checkpoints load in :class:`~textinplace.api.Extractor` as they are.
The other heads (:mod:`textinplace.vpr.heads`) are lighter alternatives over M1's last map; their
checkpoints carry the head's spec in ``card["head"]``, and load in the Extractor too.
"""

from __future__ import annotations

from typing import Any

from textinplace.backbones import Backbone, build_backbone
from textinplace.text.spotter import PPOCRDetector
from textinplace.training.config import TrainConfig
from textinplace.vpr.heads import build_branch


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


def trainable_backbone(config: TrainConfig) -> Backbone:
    """The backbone of ``config.model`` carrying the head to train, initialised from ``model.checkpoint`` if set."""
    from textinplace.vpr.checkpoint import load_checkpoint

    model = config.model
    backbone = build_backbone(model, PPOCRDetector.for_model(model), untrained=True)
    spec = head_spec(config)
    if spec is not None:
        backbone.vpr_branch = build_branch(spec)
    if model.checkpoint:
        load_checkpoint(model.checkpoint, backbone, aggregator_name(config))
    return backbone
