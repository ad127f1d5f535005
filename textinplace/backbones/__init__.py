"""Backbone configurations by name: ``ppocr`` (shared), ``effnet`` (separate models), ``resnet50``."""

from __future__ import annotations

from textinplace.backbones.base import Backbone
from textinplace.config import ModelConfig
from textinplace.text.spotter import PPOCRDetector

__all__ = ["Backbone", "build_backbone"]


def build_backbone(config: ModelConfig, detector: PPOCRDetector) -> Backbone:
    """The backbone named by ``config``, its checkpoint loaded when one is given.

    Raises:
        ValueError: an unknown name, or ``resnet50`` without a checkpoint.
    """
    if config.backbone == "ppocr":
        from textinplace.backbones.ppocr import PPOCRBackbone

        backbone: Backbone = PPOCRBackbone(detector, config.aggregator)
    elif config.backbone == "effnet":
        from textinplace.backbones.effnet import EffNetBackbone

        backbone = EffNetBackbone(config.aggregator, config.vpr_side)
    elif config.backbone == "resnet50":
        from textinplace.backbones.resnet50 import ResNet50Backbone

        if not config.checkpoint:
            raise ValueError(
                "backbone resnet50 has no offline ImageNet weights: pass checkpoint=PATH "
                "(the Bag-of-Queries resnet50_16384.pth or a TextInPlace VPR checkpoint)"
            )
        backbone = ResNet50Backbone(config.aggregator, config.vpr_side)
    else:
        raise ValueError(f"unknown backbone '{config.backbone}'; choose ppocr, effnet or resnet50")
    if config.aggregator == "boq" and not config.checkpoint:
        raise ValueError("aggregator boq needs trained weights: pass checkpoint=PATH (see `textinplace train`)")
    if config.checkpoint:
        from textinplace.vpr.checkpoint import load_checkpoint

        load_checkpoint(config.checkpoint, backbone, config.aggregator)
    return backbone
