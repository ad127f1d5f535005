"""The PP-OCRv6 recogniser shipped by rapidocr, in a trainable PyTorch form and as a fast frozen feature pass.

The recogniser (SVTR-style, ``PP-OCRv6_rec_small.onnx``) reads a BGR crop resized to height 48,
normalised to [-1, 1] and padded with zeros on the right (rapidocr's ``resize_norm_img``); it emits
``T = W / 8`` time steps of 120-d features, which the CTC head (one linear layer, 120 -> 18,710 classes,
then a softmax) turns into character probabilities. Class 0 is the CTC blank and the last is the space.

:class:`TorchRecognizer` runs the whole graph in torch (:class:`textinplace.text.onnx_torch.OnnxModule`)
and returns both the features and the logits; :func:`feature_session` is the same body cut at the
features and run by onnxruntime, for caching and fast frozen inference. :func:`read_crops` is the
recognition loop (crops of one input width batched, rapidocr's CTC decoding and word boxes) with the
probabilities supplied by any function: the shipped recogniser's session by default
(:func:`shipped_probabilities`), the adapter and bridge plug in without changing the rest.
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

from textinplace.text.onnx_models import RECOGNIZER_FILE, run_model, session, shipped_model
from textinplace.text.onnx_torch import OnnxModule

FEATURES = "p2o.pd_op.transpose.8.0"  # (N, T, 120): the sequence features before the CTC head
LOGITS = "p2o.pd_op.add.79.0"  # (N, T, 18710): before the softmax
HEAD_WEIGHT, HEAD_BIAS = "linear_8.w_0", "linear_8.b_0"
HEIGHT = 48
MIN_WIDTH = 320  # rapidocr pads every batch to at least 48 x 320 (rec_img_shape)
STRIDE = 8  # input columns per time step
FEATURE_DIM = 120
MAX_BATCH = 16  # crops per recogniser call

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


def input_width(crop_shape: tuple[int, ...], min_width: int = MIN_WIDTH) -> int:
    """The network input width of a crop of (h, w, ...) read alone: int(48 * w / h), at least ``min_width``
    (rapidocr's 320)."""
    h, w = crop_shape[:2]
    return int(HEIGHT * max(min_width / HEIGHT, w / float(h)))


def prepare(crops: list[np.ndarray], width: int | None = None) -> tuple[np.ndarray, list[int]]:
    """BGR uint8 crops (h, w, 3) -> the network input (N, 3, 48, W) and each crop's resized width.

    Exactly rapidocr's ``resize_norm_img``: W = ``width``, by default the widest :func:`input_width` of
    the batch (rapidocr's batch width), bilinear resize to height 48, (v/255 - 0.5)/0.5, zeros on the right.
    """
    if not crops:
        raise ValueError("no crops to prepare")
    for row, crop in enumerate(crops):
        if crop.ndim != 3 or crop.shape[2] != 3:
            raise ValueError(f"crop {row}: expected (h, w, 3) BGR, got shape {crop.shape}")
    width = width or max(input_width(c.shape) for c in crops)
    batch = np.zeros((len(crops), 3, HEIGHT, width), np.float32)
    widths = []
    for row, crop in enumerate(crops):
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


@cache
def recognizer_session(runtime: str = "onnxruntime") -> ort.InferenceSession:
    """A session of the whole recogniser on ``runtime`` (:func:`~textinplace.text.onnx_models.session`):
    input ``x`` (N, 3, 48, W) -> probabilities (N, W/8, V)."""
    return session(recognizer_model(), runtime)


def shipped_probabilities(
    batch: np.ndarray, indices: list[int], widths: list[int], runtime: str = "onnxruntime"
) -> np.ndarray:
    """The :data:`ProbabilityFn` of the recogniser as shipped (the default, no text branch), on ``runtime``."""
    return run_model(recognizer_session(runtime), {"x": batch})[0]


@cache
def _decoder():
    from rapidocr.ch_ppocr_rec.utils import CTCLabelDecode

    return CTCLabelDecode(character=list(characters()[1:-1]))  # it adds the blank and the space back


def read_crops(
    crops: list[np.ndarray],
    quads: np.ndarray,
    split_words: bool,
    probabilities: ProbabilityFn,
    min_width: int = MIN_WIDTH,
):
    """Read BGR line crops with the probabilities from ``probabilities``, batched over crops of one width.

    Each crop is read exactly as it would be alone (rapidocr with one crop: :func:`input_width`, zeros to
    the right up to 320); crops of the same input width (every crop up to 320/48 wide) share one batch
    of up to :data:`MAX_BATCH`. Decoding and word boxes are rapidocr's (``CTCLabelDecode``, ``CalRecBoxes``).
    ``min_width``: a short crop is padded to this width instead (a door plate, ~100-150 wide at the
    network's height, is then read at about its own width: ``StreamConfig.read_line_width``).

    Returns:
        (texts, scores, word_results): per crop its line text and confidence, and, with ``split_words``,
        rapidocr's per-word results ``[(word, confidence, box), ...]`` (else None).
    """
    from rapidocr.cal_rec_boxes import CalRecBoxes
    from rapidocr.ch_ppocr_rec import TextRecOutput

    input_widths = [input_width(c.shape, min_width) for c in crops]
    results: list = [None] * len(crops)
    for width in sorted(set(input_widths)):
        members = [i for i, w in enumerate(input_widths) if w == width]
        for start in range(0, len(members), MAX_BATCH):
            indices = members[start : start + MAX_BATCH]
            batch, widths = prepare([crops[i] for i in indices], width)
            probs = probabilities(batch, indices, widths)
            for row, index in enumerate(indices):
                ratio = crops[index].shape[1] / float(crops[index].shape[0])
                alone = max(min_width / HEIGHT, ratio)  # rapidocr's max_wh_ratio for this crop alone
                lines, words = _decoder()(probs[row : row + 1], split_words, wh_ratio_list=[ratio], max_wh_ratio=alone)
                results[index] = (lines[0], words[0] if split_words else None)
    texts = tuple(str(r[0][0]) for r in results)
    scores = [float(r[0][1]) for r in results]
    if not split_words:
        return texts, scores, None
    output = TextRecOutput(imgs=crops, txts=texts, scores=scores, word_results=tuple(r[1] for r in results))
    return texts, scores, CalRecBoxes()(crops, quads, output).word_results
