"""The VPR branch: an optional trainable trunk M_VPR on one of M1's stages, then an aggregator."""

from __future__ import annotations

import torch
from torch import nn

from textinplace.vpr.aggregators import BoQ, GeM


class VPRBranch(nn.Module):
    """M_VPR + aggregator.

    Args:
        aggregator: maps (B, C, h, w) to (B, D) unit-norm descriptors.
        output_dim: D.
        trunk: trainable layers between M1 and the aggregator (ResNet-50's layer2 + layer3), or None.
        stage: which of M1's feature maps feeds the trunk (default the last).

    Shapes: list of (B, C_i, h_i, w_i) -> (B, D).
    """

    def __init__(self, aggregator: nn.Module, output_dim: int, trunk: nn.Module | None = None, stage: int = -1):
        super().__init__()
        self.trunk = trunk if trunk is not None else nn.Identity()
        self.aggregator = aggregator
        self.output_dim = output_dim
        self.stage = stage

    def forward(self, shared: list[torch.Tensor]) -> torch.Tensor:
        return self.aggregator(self.trunk(shared[self.stage]))


def make_aggregator(name: str, in_channels: int, proj_channels: int = 512, row_dim: int = 8) -> tuple[nn.Module, int]:
    """(aggregator, descriptor dim) for ``gem`` or ``boq`` over ``in_channels`` features."""
    if name == "gem":
        return GeM(p=3.0), in_channels
    if name == "boq":
        boq = BoQ(in_channels=in_channels, proj_channels=proj_channels, num_queries=64, num_layers=2, row_dim=row_dim)
        return boq, boq.output_dim
    raise ValueError(f"unknown aggregator '{name}'; choose gem or boq")
