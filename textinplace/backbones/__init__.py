"""Backbone configurations by name: ``ppocr`` (shared), ``effnet`` (separate models), ``resnet50``."""

from __future__ import annotations

from textinplace.backbones.base import Backbone
from textinplace.config import ModelConfig
from textinplace.text.spotter import PPOCRDetector

__all__ = ["Backbone", "build_backbone"]


def build_backbone(config: ModelConfig, detector: PPOCRDetector, untrained: bool = False) -> Backbone:
    """The backbone named by ``config``, its checkpoint loaded when one is given; with ``untrained`` (for
    training) a trained aggregator may start from scratch and the checkpoint is not loaded.

    Raises:
        ValueError: an unknown name, or ``resnet50`` or a trained aggregator without a checkpoint.
    """
    native = config.aggregator if config.aggregator in ("gem", "boq") else "gem"  # linear/conv: from the checkpoint
    if config.backbone == "ppocr":
        from textinplace.backbones.ppocr import PPOCRBackbone

        backbone: Backbone = PPOCRBackbone(detector, native)
    elif config.backbone == "effnet":
        from textinplace.backbones.effnet import EffNetBackbone

        backbone = EffNetBackbone(native, config.vpr_side, config.vpr_runtime)
    elif config.backbone == "resnet50":
        from textinplace.backbones.resnet50 import ResNet50Backbone

        if not config.checkpoint:
            raise ValueError(
                "backbone resnet50 has no offline ImageNet weights: pass checkpoint=PATH "
                "(the Bag-of-Queries resnet50_16384.pth or a TextInPlace VPR checkpoint)"
            )
        backbone = ResNet50Backbone(native, config.vpr_side)
    else:
        raise ValueError(f"unknown backbone '{config.backbone}'; choose ppocr, effnet or resnet50")
    if untrained:
        return backbone
    if config.aggregator != "gem" and not config.checkpoint:
        raise ValueError(
            f"aggregator {config.aggregator} needs trained weights: pass checkpoint=PATH or a shipped name "
            "(see `textinplace train`)"
        )
    if config.checkpoint:
        from textinplace.vpr.checkpoint import load_checkpoint

        load_checkpoint(config.checkpoint, backbone, config.aggregator)
    return backbone
