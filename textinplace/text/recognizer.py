"""The PP-OCRv6 recogniser shipped by rapidocr, in a trainable PyTorch form and as a fast frozen feature pass.

The recogniser (SVTR-style, ``PP-OCRv6_rec_small.onnx``) reads a BGR crop resized to height 48,
normalised to [-1, 1] and padded with zeros on the right (rapidocr's ``resize_norm_img``); it emits
``T = W / 8`` time steps of 120-d features, which the CTC head (one linear layer, 120 -> 18,710 classes,
then a softmax) turns into character probabilities. Class 0 is the CTC blank and the last is the space.

:class:`TorchRecognizer` runs the whole graph in torch (:class:`textinplace.text.onnx_torch.OnnxModule`)
and returns both the features and the logits; :func:`feature_session` is the same body cut at the
features and run by onnxruntime, for caching and fast frozen inference. :func:`read_crops` is
rapidocr's recognition loop (sorting by aspect ratio, batches of 6, CTC decoding, word boxes) with the
probabilities supplied by any function, so the adapter and bridge plug in without changing the rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from textinplace.text.onnx_models import RECOGNIZER_FILE, session, shipped_model
from textinplace.text.onnx_torch import OnnxModule

FEATURES = "p2o.pd_op.transpose.8.0"  # (N, T, 120): the sequence features before the CTC head
LOGITS = "p2o.pd_op.add.79.0"  # (N, T, 18710): before the softmax
HEAD_WEIGHT, HEAD_BIAS = "linear_8.w_0", "linear_8.b_0"
HEIGHT = 48
MIN_WIDTH = 320  # rapidocr pads every batch to at least 48 x 320 (rec_img_shape)
STRIDE = 8  # input columns per time step
FEATURE_DIM = 120
BATCH = 6  # rapidocr's rec_batch_num

# probabilities for one batch: (network input (B, 3, 48, W), indices of its crops, their resized widths) -> (B, T, V)
ProbabilityFn = Callable[[np.ndarray, list[int], list[int]], np.ndarray]


@cache
def recognizer_model() -> onnx.ModelProto:
    return shipped_model(RECOGNIZER_FILE)


@cache
def characters() -> tuple[str, ...]:
    """The CTC classes: blank, the model's dictionary (from the ONNX metadata), space — rapidocr's order."""
    meta = {p.key: p.value for p in recognizer_model().metadata_props}
    return ("blank", *meta["character"].splitlines(), " ")


@cache
def char_index() -> dict[str, int]:
    table: dict[str, int] = {}
    for index, char in enumerate(characters()):
        if index > 0:
            table.setdefault(char, index)
    return table


def encode(text: str) -> list[int] | None:
    """Class indices of a transcription, or None when a character is outside the dictionary."""
    table = char_index()
    indices = [table.get(c) for c in text]
    return None if not indices or any(i is None for i in indices) else indices  # type: ignore[return-value]


def greedy_decode(log_probs: torch.Tensor | np.ndarray, lengths: list[int] | None = None) -> list[str]:
    """Best-path CTC decoding of (N, T, V) scores (repeats merged, blanks dropped), per row up to ``lengths``."""
    best = log_probs.argmax(-1)
    best = best.cpu().numpy() if isinstance(best, torch.Tensor) else np.asarray(best)
    chars = characters()
    texts = []
    for row, path in enumerate(best):
        path = path[: lengths[row]] if lengths is not None else path
        keep = np.ones(len(path), bool)
        keep[1:] = path[1:] != path[:-1]
        texts.append("".join(chars[i] for i in path[keep & (path != 0)]))
    return texts


def resize_width(crop_shape: tuple[int, ...], width: int) -> int:
    """The width rapidocr resizes a crop of (h, w, ...) to, inside a batch padded to ``width``."""
    h, w = crop_shape[:2]
    return min(width, int(math.ceil(HEIGHT * w / float(h))))


def prepare(crops: list[np.ndarray], max_wh_ratio: float | None = None) -> tuple[np.ndarray, list[int]]:
    """BGR uint8 crops (h, w, 3) -> the network input (N, 3, 48, W) and each crop's resized width.

    Exactly rapidocr's ``resize_norm_img``: W = int(48 * r) for r the largest width/height ratio of the
    batch (at least 320/48), bilinear resize to height 48, (v/255 - 0.5)/0.5, zeros on the right.
    """
    if not crops:
        raise ValueError("no crops to prepare")
    ratio = max([MIN_WIDTH / HEIGHT] + [c.shape[1] / float(c.shape[0]) for c in crops])
    ratio = max(ratio, max_wh_ratio or 0.0)
    width = int(HEIGHT * ratio)
    batch = np.zeros((len(crops), 3, HEIGHT, width), np.float32)
    widths = []
    for row, crop in enumerate(crops):
        if crop.ndim != 3 or crop.shape[2] != 3:
            raise ValueError(f"crop {row}: expected (h, w, 3) BGR, got shape {crop.shape}")
        resized_w = resize_width(crop.shape, width)
        resized = cv2.resize(crop, (resized_w, HEIGHT)).astype(np.float32).transpose(2, 0, 1) / 255
        batch[row, :, :, :resized_w] = (resized - 0.5) / 0.5
        widths.append(resized_w)
    return batch, widths


def valid_steps(resized_width: int, total_steps: int) -> int:
    """Time steps that see the crop rather than the zero padding (at least 1)."""
    return max(1, min(total_steps, math.ceil(resized_width / STRIDE)))


class TorchRecognizer(nn.Module):
    """The whole PP-OCRv6 recogniser in torch: (N, 3, 48, W) -> features (N, W/8, 120), logits (N, W/8, 18710).

    Args:
        trainable: whether the body's and the head's weights require gradients (frozen by default).
    """

    def __init__(self, trainable: bool = False):
        super().__init__()
        model = recognizer_model()
        self.body = OnnxModule(model, outputs=[FEATURES], trainable=trainable)
        weight = self.body.initializer(HEAD_WEIGHT).detach()  # (120, V) for x @ w
        bias = self.body.initializer(HEAD_BIAS).detach()
        self.head = nn.Linear(weight.shape[0], weight.shape[1])
        with torch.no_grad():
            self.head.weight.copy_(weight.t())
            self.head.bias.copy_(bias)
        self.head.requires_grad_(trainable)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, 48, W) -> (N, W/8, 120)."""
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] != HEIGHT:
            raise ValueError(f"expected (N, 3, {HEIGHT}, W) input, got {tuple(x.shape)}")
        return self.body(x)[FEATURES]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3, 48, W) -> (features (N, T, 120), logits (N, T, V)); softmax(logits) = the ONNX output."""
        features = self.features(x)
        return features, self.head(features)


@cache
def _frozen_head() -> tuple[torch.Tensor, torch.Tensor]:
    init = {t.name: t for t in recognizer_model().graph.initializer}
    weight = torch.from_numpy(onnx.numpy_helper.to_array(init[HEAD_WEIGHT]).T.copy())
    bias = torch.from_numpy(onnx.numpy_helper.to_array(init[HEAD_BIAS]).copy())
    return weight, bias


def head_logits(features: torch.Tensor) -> torch.Tensor:
    """The frozen CTC head: (N, T, 120) -> logits (N, T, V), without building the whole torch recogniser."""
    weight, bias = _frozen_head()
    return torch.nn.functional.linear(features, weight, bias)


@cache
def feature_session() -> ort.InferenceSession:
    """onnxruntime session of the recogniser cut at :data:`FEATURES`: input ``x`` -> (N, T, 120)."""
    model = recognizer_model()
    cut = onnx.utils.Extractor(model).extract_model([model.graph.input[0].name], [FEATURES])
    return session(cut)


def frozen_features(batch: np.ndarray) -> np.ndarray:
    """(N, 3, 48, W) network input -> (N, W/8, 120) features, by onnxruntime."""
    return feature_session().run(None, {"x": batch})[0]


def read_crops(crops: list[np.ndarray], quads: np.ndarray, split_words: bool, probabilities: ProbabilityFn):
    """rapidocr's recognition loop with the probabilities from ``probabilities``.

    Crops sorted by aspect ratio, batches of :data:`BATCH`, decoding and word boxes exactly as
    ``rapidocr.ch_ppocr_rec.TextRecognizer`` and ``CalRecBoxes`` do.

    Returns:
        (texts, scores, word_results): per crop its line text and confidence, and, with ``split_words``,
        rapidocr's per-word results ``[(word, confidence, box), ...]`` (else None).
    """
    from rapidocr.cal_rec_boxes import CalRecBoxes
    from rapidocr.ch_ppocr_rec import TextRecOutput

    from textinplace.text.spotter import _recognizer

    decoder = _recognizer().postprocess_op
    order = np.argsort(np.array([c.shape[1] / float(c.shape[0]) for c in crops]))
    results: list = [None] * len(crops)
    for start in range(0, len(crops), BATCH):
        indices = [int(i) for i in order[start : start + BATCH]]
        group = [crops[i] for i in indices]
        ratios = [c.shape[1] / float(c.shape[0]) for c in group]
        max_ratio = max([MIN_WIDTH / HEIGHT] + ratios)
        batch, widths = prepare(group, max_ratio)
        probs = probabilities(batch, indices, widths)
        lines, words = decoder(probs, split_words, wh_ratio_list=ratios, max_wh_ratio=max_ratio)
        for row, index in enumerate(indices):
            results[index] = (lines[row], words[row] if split_words else None)
    texts = tuple(str(r[0][0]) for r in results)
    scores = [float(r[0][1]) for r in results]
    if not split_words:
        return texts, scores, None
    output = TextRecOutput(imgs=crops, txts=texts, scores=scores, word_results=tuple(r[1] for r in results))
    return texts, scores, CalRecBoxes()(crops, quads, output).word_results
