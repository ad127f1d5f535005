"""VPR heads lighter than the backbones' own branches, over M1's last map; a checkpoint of one carries its
spec in ``card["head"]``, from which :func:`build_branch` rebuilds the module (see ``textinplace train``)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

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
