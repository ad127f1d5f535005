"""What every backbone configuration provides: a frozen shared part M1 and a trainable VPR branch."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
import torch
from torch import nn


class Backbone(ABC):
    """A local-parameter-sharing backbone.

    :meth:`shared` runs the frozen part M1 once per image. :attr:`vpr_branch` (M_VPR + aggregator, a
    torch module) maps M1's output to the global descriptor; training only touches it, on cached M1
    features. :meth:`text_probability` gives the text detector's probability map from the same M1
    output when the detector shares it, or None when the spotter must run on its own.
    """

    name: str
    vpr_branch: nn.Module
    shares_text: bool = False  # whether the text detector reads M1's output (see text_probability)

    @abstractmethod
    def shared(self, image: np.ndarray) -> list[torch.Tensor]:
        """RGB uint8 (H, W, 3) -> M1's feature maps, each (1, C, h, w)."""

    def text_probability(self, shared: list[torch.Tensor]) -> np.ndarray | None:
        """The DB probability map (1, 1, H, W) computed on the shared features, if the detector shares M1."""
        return None

    @torch.inference_mode()
    def describe(self, shared: list[torch.Tensor]) -> np.ndarray:
        """M1's features -> the (D,) float32 L2-normalised global descriptor."""
        self.vpr_branch.eval()
        return self.vpr_branch(shared)[0].float().numpy()

    def parts(self) -> dict[str, nn.Module]:
        """The torch modules a checkpoint holds, by name (M1 too where it is a torch module)."""
        return {"vpr_branch": self.vpr_branch}

    @property
    def descriptor_dim(self) -> int:
        return int(self.vpr_branch.output_dim)
