"""Aggregators that turn a feature map into an L2-normalised global descriptor.

Both take ``(B, C, H, W)`` features and return ``(B, D)`` float descriptors of unit L2 norm.
Parameter names of :class:`BoQ` follow the Bag-of-Queries release, so its checkpoints load as they are.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def gem(features: torch.Tensor, p: float = 3.0, eps: float = 1e-6) -> torch.Tensor:
    """Generalised-mean pooling.

    Args:
        features: (B, C, H, W) feature map.
        p: the pooling exponent (1 = average, large = max).

    Returns:
        (B, C) L2-normalised descriptors.
    """
    if features.ndim != 4:
        raise ValueError(f"gem expects (B, C, H, W) features, got shape {tuple(features.shape)}")
    pooled = features.clamp(min=eps).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)
    return F.normalize(pooled, p=2, dim=-1)


class GeM(nn.Module):
    """Module form of :func:`gem` with a learnable exponent."""

    def __init__(self, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return gem(features, self.p, self.eps)


class BoQBlock(nn.Module):
    """One Bag-of-Queries block: encode the features, let learnable queries attend to them.

    Input ``(B, N, D)`` tokens; returns the encoded tokens ``(B, N, D)`` and the block's output
    ``(B, num_queries, D)``.
    """

    def __init__(self, dim: int, num_queries: int, num_heads: int) -> None:
        super().__init__()
        self.encoder = nn.TransformerEncoderLayer(
            d_model=dim, nhead=num_heads, dim_feedforward=4 * dim, dropout=0.0, batch_first=True
        )
        self.queries = nn.Parameter(torch.randn(1, num_queries, dim))
        self.self_attn = nn.MultiheadAttention(dim, num_heads=num_heads, batch_first=True)
        self.norm_q = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads=num_heads, batch_first=True)
        self.norm_out = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        tokens = self.encoder(tokens)
        queries = self.queries.expand(tokens.shape[0], -1, -1)
        queries = self.norm_q(queries + self.self_attn(queries, queries, queries, need_weights=False)[0])
        out = self.cross_attn(queries, tokens, tokens, need_weights=False)[0]
        return tokens, self.norm_out(out)


class BoQ(nn.Module):
    """Bag-of-Queries aggregation (Ali-bey et al., CVPR 2024) as TextInPlace uses it.

    A 3x3 convolution projects ``in_channels`` to ``proj_channels``; ``num_layers`` blocks of
    ``num_queries`` queries each; their outputs are concatenated and a linear layer over the query
    axis reduces them to ``row_dim`` rows: a ``proj_channels * row_dim`` descriptor (512 x 32 =
    16384 for ResNet-50).

    Shapes: (B, in_channels, H, W) -> (B, proj_channels * row_dim).
    """

    def __init__(
        self,
        in_channels: int = 1024,
        proj_channels: int = 512,
        num_queries: int = 64,
        num_layers: int = 2,
        row_dim: int = 32,
    ) -> None:
        super().__init__()
        if proj_channels % 64:
            raise ValueError(f"proj_channels must be a multiple of 64 (one head per 64), got {proj_channels}")
        self.proj_c = nn.Conv2d(in_channels, proj_channels, kernel_size=3, padding=1)
        self.norm_input = nn.LayerNorm(proj_channels)
        self.boqs = nn.ModuleList(
            BoQBlock(proj_channels, num_queries, num_heads=proj_channels // 64) for _ in range(num_layers)
        )
        self.fc = nn.Linear(num_layers * num_queries, row_dim)
        self.in_channels = in_channels

    @property
    def output_dim(self) -> int:
        return self.proj_c.out_channels * self.fc.out_features

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.ndim != 4 or features.shape[1] != self.in_channels:
            raise ValueError(f"BoQ expects (B, {self.in_channels}, H, W) features, got shape {tuple(features.shape)}")
        tokens = self.norm_input(self.proj_c(features).flatten(2).transpose(1, 2))
        outs = []
        for block in self.boqs:
            tokens, out = block(tokens)
            outs.append(out)
        rows = self.fc(torch.cat(outs, dim=1).transpose(1, 2))
        return F.normalize(rows.flatten(1), p=2, dim=-1)
