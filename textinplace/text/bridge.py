"""The adapter and the bridge between the PP-OCRv6 detector and recogniser ("Bridging the Gap Between
End-to-end and Two-step Text Spotting", CVPR 2024), on CPU.

* Adapter: ``F' = F + W2 act(W1 F)`` on the recogniser's sequence features F (N, T, 120), the features
  right before the CTC head. W2 and its bias start at zero, so an untrained adapter is the identity.
* Bridge: ``F' = F + Linear(MHA(Conv(F_crop)))``, where F_crop is the detector backbone's stride-4 and
  stride-8 maps sampled inside the word's quadrilateral (rectified with a perspective grid and
  ``grid_sample``: a RoIAlign without torchvision), one column per recogniser time step. The final
  Linear starts at zero, so an untrained bridge adds nothing.

:class:`TextBranch` holds either or both, applies bridge then adapter, and ends with the frozen CTC head.
Everything here is plain torch; the frozen detector and recogniser run in onnxruntime.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from textinplace.config import text_weights_path
from textinplace.text.recognizer import FEATURE_DIM, STRIDE, head_logits

CROP_ROWS = 4  # rows of the rectified feature crop
BRIDGE_CHANNELS = (48, 96)  # the detector stages the bridge samples (strides 4 and 8)


def adapter(
    features: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor
) -> torch.Tensor:
    """Functional adapter: features (N, T, C) + (GELU(features @ w1.T + b1) @ w2.T + b2); w1 (H, C), w2 (C, H)."""
    if features.dim() != 3 or features.shape[-1] != w1.shape[1] or w2.shape != (w1.shape[1], w1.shape[0]):
        raise ValueError(f"adapter: features {tuple(features.shape)}, w1 {tuple(w1.shape)}, w2 {tuple(w2.shape)}")
    return features + F.linear(F.gelu(F.linear(features, w1, b1)), w2, b2)


class Adapter(nn.Module):
    """Two linear layers and a GELU with a residual, on (N, T, dim) features; identity at initialisation."""

    def __init__(self, dim: int = FEATURE_DIM, hidden: int = 256):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return adapter(features, self.fc1.weight, self.fc1.bias, self.fc2.weight, self.fc2.bias)


def homographies(quads: torch.Tensor) -> torch.Tensor:
    """(N, 4, 2) corners (top-left, top-right, bottom-right, bottom-left) -> (N, 3, 3) maps of the unit square.

    H @ [u, v, 1] is the point at fractions (u, v) of the word's width and height (u, v in [0, 1]).
    """
    if quads.dim() != 3 or quads.shape[1:] != (4, 2):
        raise ValueError(f"expected quads (N, 4, 2), got {tuple(quads.shape)}")
    quads = quads.double()
    src = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    rows = []
    for (u, v), k in zip(src.tolist(), range(4)):
        x, y = quads[:, k, 0], quads[:, k, 1]
        one, zero = torch.ones_like(x), torch.zeros_like(x)
        rows.append(torch.stack([one * u, one * v, one, zero, zero, zero, -u * x, -v * x], -1))
        rows.append(torch.stack([zero, zero, zero, one * u, one * v, one, -u * y, -v * y], -1))
    a = torch.stack(rows, 1)  # (N, 8, 8)
    b = quads.reshape(-1, 8)  # x0, y0, x1, y1, ...
    h = torch.linalg.solve(a, b)
    return torch.cat([h, torch.ones_like(h[:, :1])], 1).reshape(-1, 3, 3)


def rectify(
    maps: list[torch.Tensor], quads: torch.Tensor, columns: torch.Tensor, rows: int = CROP_ROWS
) -> torch.Tensor:
    """Sample feature maps inside quadrilaterals: the rectified crops (N, sum C, rows, K).

    Args:
        maps: (1, C_i, H_i, W_i) maps of one image, all covering the same network input.
        quads: (N, 4, 2) corners in the network input's normalised coordinates ([-1, 1], x then y),
            ordered top-left, top-right, bottom-right, bottom-left of the text as the recogniser reads it.
        columns: (N, K) fractions of the word's width (0 = left edge, 1 = right edge) of each sampled column.
        rows: rows sampled at the centres of equal bands of the word's height.
    """
    if columns.dim() != 2 or columns.shape[0] != quads.shape[0]:
        raise ValueError(f"columns {tuple(columns.shape)} do not match quads {tuple(quads.shape)}")
    n, k = columns.shape
    if n == 0:
        return torch.zeros(0, sum(m.shape[1] for m in maps), rows, k)
    h = homographies(quads)
    v = (torch.arange(rows, dtype=torch.float64) + 0.5) / rows
    uu = columns.double()[:, None, :].expand(n, rows, k)
    vv = v[None, :, None].expand(n, rows, k)
    points = torch.stack([uu, vv, torch.ones_like(uu)], -1) @ h.transpose(1, 2)[:, None]  # (N, rows, K, 3)
    grid = (points[..., :2] / points[..., 2:].clamp_min(1e-9)).float()
    crops = []
    for feature_map in maps:
        if feature_map.dim() != 4 or feature_map.shape[0] != 1:
            raise ValueError(f"expected one image's map (1, C, H, W), got {tuple(feature_map.shape)}")
        crops.append(F.grid_sample(feature_map.expand(n, -1, -1, -1), grid, align_corners=False))
    return torch.cat(crops, 1)


def reading_quads(quads: np.ndarray, network_size: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray:
    """Image-pixel quads (N, 4, 2) -> normalised network-input corners in the recogniser's reading order.

    ``crop_quad`` turns a crop upright (rotates it a quarter turn) when it is 1.5 times taller than
    wide; the corners are rolled the same way so the sampled columns follow the recognised text.
    ``network_size`` and ``image_size`` are (width, height).
    """
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 2)
    out = quads.copy()
    for i, q in enumerate(quads):
        width = max(np.linalg.norm(q[0] - q[1]), np.linalg.norm(q[2] - q[3]))
        height = max(np.linalg.norm(q[0] - q[3]), np.linalg.norm(q[1] - q[2]))
        if int(height) >= 1.5 * max(int(width), 1):
            out[i] = q[[1, 2, 3, 0]]
    scale = np.array([network_size[0] / image_size[0], network_size[1] / image_size[1]])
    pixels = out * scale
    return (2.0 * pixels / np.array(network_size, np.float64) - 1.0).astype(np.float32)


def step_columns(resized_widths: list[int], steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per crop, the word-width fraction under each recogniser time step (N, T) and which steps see the word.

    Step t covers input columns [8t, 8t + 8) of a crop resized to width w (the rest is zero padding).
    """
    t = torch.arange(steps, dtype=torch.float32)
    widths = torch.tensor(resized_widths, dtype=torch.float32)[:, None]
    columns = ((t[None] + 0.5) * STRIDE / widths).clamp(0, 1)
    valid = (t[None] * STRIDE) < widths
    return columns, valid


class Bridge(nn.Module):
    """Detector features inside the word -> a residual on the recogniser's features (zero at initialisation).

    ``forward(crop, valid)``: crop (N, C_in, rows, T) from :func:`rectify`, valid (N, T) bool -> (N, T, dim).
    """

    def __init__(
        self, in_channels: int = sum(BRIDGE_CHANNELS), dim: int = FEATURE_DIM, heads: int = 4, rows: int = CROP_ROWS
    ):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, dim, kernel_size=3, padding=1), nn.GELU(), nn.Conv2d(dim, dim, (rows, 1))
        )
        self.norm = nn.LayerNorm(dim)
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.rows = rows

    def forward(self, crop: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        if crop.dim() != 4 or crop.shape[2] != self.rows or valid.shape != (crop.shape[0], crop.shape[3]):
            raise ValueError(f"bridge: crop {tuple(crop.shape)} (N, C, {self.rows}, T), valid {tuple(valid.shape)}")
        x = self.conv(crop).squeeze(2).transpose(1, 2)  # (N, T, dim)
        x = self.norm(x)
        x, _ = self.attention(x, x, x, key_padding_mask=~valid, need_weights=False)
        return self.out(x) * valid[..., None]


@dataclass(frozen=True)
class BranchInput:
    """What the trainable branch reads for N crops: recogniser features (N, T, 120), optional bridge crops
    (N, C, rows, T) and the valid-step mask (N, T)."""

    features: torch.Tensor
    valid: torch.Tensor
    crop: torch.Tensor | None = None


class TextBranch(nn.Module):
    """The trainable part of the text branch: [bridge] then [adapter] then the frozen CTC head.

    ``mode``: ``adapter`` or ``bridge`` (adapter + bridge). ``forward`` returns logits (N, T, V).
    """

    def __init__(self, mode: str = "adapter", hidden: int = 256):
        super().__init__()
        if mode not in ("adapter", "bridge"):
            raise ValueError(f"text branch mode {mode!r}: expected 'adapter' or 'bridge'")
        self.mode = mode
        self.adapter = Adapter(FEATURE_DIM, hidden)
        self.bridge = Bridge() if mode == "bridge" else None

    def refine(self, batch: BranchInput) -> torch.Tensor:
        """(N, T, 120) features after the bridge and the adapter."""
        features = batch.features
        if self.bridge is not None:
            if batch.crop is None:
                raise ValueError("the bridge needs the detector-feature crops")
            features = features + self.bridge(batch.crop, batch.valid)
        return self.adapter(features)

    def forward(self, batch: BranchInput) -> torch.Tensor:
        return head_logits(self.refine(batch))

    def save(self, path) -> None:
        torch.save({"mode": self.mode, "hidden": self.adapter.fc1.out_features, "state": self.state_dict()}, path)

    @classmethod
    def load(cls, path) -> TextBranch:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        branch = cls(payload["mode"], payload["hidden"])
        branch.load_state_dict(payload["state"])
        return branch.eval()


def stage_maps(stages: list[np.ndarray]) -> list[torch.Tensor]:
    """The detector stages the bridge reads (strides 4 and 8) from the backbone's four outputs."""
    return [torch.from_numpy(np.ascontiguousarray(s)) for s in stages[: len(BRIDGE_CHANNELS)]]


def bridge_crops(maps: list[torch.Tensor], reading: np.ndarray, widths: list[int], steps: int) -> torch.Tensor:
    """Rectified detector-feature crops (N, 144, rows, steps) for N words of one image.

    ``reading``: (N, 4, 2) normalised corners from :func:`reading_quads`; ``widths``: each crop's
    resized width in the recogniser input (so column t lies under recogniser step t).
    """
    columns, _ = step_columns(widths, steps)
    return rectify(maps, torch.from_numpy(np.asarray(reading, np.float32)), columns)


def branch_probabilities(branch: TextBranch, maps: list[torch.Tensor] | None, reading: np.ndarray | None):
    """A :data:`textinplace.text.recognizer.ProbabilityFn` for one image: frozen recogniser features
    (onnxruntime), then ``branch`` (and the bridge crops of ``maps`` at the ``reading`` quads)."""
    from textinplace.text.recognizer import frozen_features

    def probabilities(batch: np.ndarray, indices: list[int], widths: list[int]) -> np.ndarray:
        features = torch.from_numpy(frozen_features(batch))
        steps = features.shape[1]
        _, valid = step_columns(widths, steps)
        crop = None
        if branch.bridge is not None:
            if maps is None or reading is None:
                raise ValueError("the bridge needs the detector stages and the boxes")
            crop = bridge_crops(maps, reading[indices], widths, steps)
        with torch.no_grad():
            return torch.softmax(branch(BranchInput(features, valid, crop)), -1).numpy()

    return probabilities


def load_text_branch(mode: str, path: str | Path | None = None) -> TextBranch | None:
    """The trained :class:`TextBranch` for ``mode`` (None for ``off``), checked to be of that mode."""
    if mode == "off":
        return None
    branch = TextBranch.load(text_weights_path(mode, path))
    if branch.mode != mode:
        raise ValueError(f"{path}: holds a {branch.mode!r} text branch, not {mode!r}")
    return branch
