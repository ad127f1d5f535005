"""The shared configuration: M1 is the PP-OCRv6 text detector's backbone (PP-HGNet-small, ONNX).

One pass of M1 per image feeds both branches: the VPR branch pools its last stage (384 channels at
stride 32), and the detector's head turns the same four stage maps into the text probability map.
"""

from __future__ import annotations

import numpy as np
import torch

from textinplace.backbones.base import Backbone
from textinplace.text.spotter import STAGE_CHANNELS, PPOCRDetector
from textinplace.vpr.branch import VPRBranch, make_aggregator


class PPOCRBackbone(Backbone):
    """PP-OCRv6 detector backbone shared by the VPR branch and the text detector."""

    name = "ppocr"
    shares_text = True

    def __init__(self, detector: PPOCRDetector, aggregator: str = "gem"):
        self.detector = detector
        agg, dim = make_aggregator(aggregator, STAGE_CHANNELS[-1], proj_channels=384, row_dim=8)
        self.vpr_branch = VPRBranch(agg, dim)

    def shared(self, image: np.ndarray) -> list[torch.Tensor]:
        stages = self.detector.backbone(self.detector.prepare(image))
        return [torch.from_numpy(s) for s in stages]

    def text_probability(self, shared: list[torch.Tensor]) -> np.ndarray:
        return self.detector.probability([s.numpy() for s in shared])
