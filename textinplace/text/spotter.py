"""The scene-text-spotting branch: the PP-OCRv6 DB detector cut into backbone + head, and its recogniser.

The detector ONNX file shipped by rapidocr is cut with ``onnx`` into the backbone (input -> four stage
outputs, strides 4/8/16/32) and the head (stages -> text probability map). The backbone is the shared
part M1 of the ``ppocr`` configuration; the head, the DB post-processing and the recogniser form the
rest of the branch. Where nobody needs the stage maps (the ``effnet`` default) the whole file runs as
one session: the same map, without the stage maps' layout conversions at the cut (faster; RESULTS.md). The
file's subnormal weights are flushed first (:mod:`textinplace.text.onnx_models`).
Nothing is downloaded: every weight comes inside the rapidocr package.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cache, partial

import numpy as np
import onnx
import onnxruntime as ort

from textinplace.config import ModelConfig, checked_runtime
from textinplace.images import resize_long_side
from textinplace.text.normalize import trim_edge_punctuation
from textinplace.text.onnx_models import DETECTOR_FILE, DIRECTION_FILE, run_model, session, shipped_model
from textinplace.text.recognizer import MIN_WIDTH, ProbabilityFn, read_crops, shipped_probabilities
from textinplace.text.recognizer import prepare as prepare_crops

STAGE_OUTPUTS = ("Add.33", "Add.65", "Add.121", "Add.153")
STAGE_CHANNELS = (48, 96, 192, 384)
NORMALISATIONS = {  # name -> (mean, std) per channel of the BGR input in [0, 1]
    "half": (np.float32(0.5), np.float32(0.5)),
    "imagenet": (np.array([0.485, 0.456, 0.406], np.float32), np.array([0.229, 0.224, 0.225], np.float32)),
}


@dataclass(frozen=True)
class TextBox:
    """One read text: the string, the recogniser's confidence and the quadrilateral (4 x [x, y])."""

    text: str
    score: float
    quad: tuple[tuple[float, float], ...]

    def to_dict(self) -> dict:
        return {"text": self.text, "score": round(float(self.score), 4), "quad": [list(p) for p in self.quad]}

    @classmethod
    def from_dict(cls, data: dict) -> TextBox:
        return cls(str(data["text"]), float(data["score"]), tuple(tuple(map(float, p)) for p in data["quad"]))


@dataclass(frozen=True)
class ReadLine:
    """One detected text line as read: its quadrilateral (4 x [x, y]), the recogniser's confidence, the
    words kept of it (cleaned, none empty; none below the spotter's ``min_score``) and the line's height
    in pixels when it was read."""

    quad: tuple[tuple[float, float], ...]
    score: float
    words: tuple[TextBox, ...]
    read_height: float

    def moved(self, quad: np.ndarray) -> ReadLine:
        """This line at ``quad`` (4, 2): its words follow the map between the two lines' bounding boxes."""
        (x0, y0), (x1, y1) = np.min(self.quad, axis=0), np.max(self.quad, axis=0)
        (u0, v0), (u1, v1) = quad.min(axis=0), quad.max(axis=0)
        scale = np.array([(u1 - u0) / max(x1 - x0, 1e-6), (v1 - v0) / max(y1 - y0, 1e-6)])
        offset = np.array([u0, v0]) - scale * np.array([x0, y0])
        words = tuple(TextBox(w.text, w.score, _quad(np.asarray(w.quad) * scale + offset)) for w in self.words)
        return replace(self, quad=_quad(quad), words=words)


def line_words(lines: Sequence[ReadLine]) -> list[TextBox]:
    """The words of ``lines``, in order."""
    return [box for line in lines for box in line.words]


CARRY_IOU = 0.5  # a detected line and a carried one this much overlapping (bounding boxes) are one line
CARRY_GROWTH = 1.25  # ... unless it grew past this since it was read: nearer, it may read better


def carried_line(quad: np.ndarray, carried: Sequence[ReadLine]) -> ReadLine | None:
    """The carried line that a detected ``quad`` (4, 2) shows again, moved to it, or None: the one its
    bounding box overlaps most, with IoU at least :data:`CARRY_IOU`, no more than :data:`CARRY_GROWTH`
    times as tall as when it was read."""
    best, best_iou = None, CARRY_IOU
    for line in carried:
        iou = _box_iou(quad, np.asarray(line.quad))
        if iou >= best_iou and _height(quad) <= CARRY_GROWTH * line.read_height:
            best, best_iou = line, iou
    return None if best is None else best.moved(np.asarray(quad, np.float32))


def _box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of the axis-aligned bounding boxes of two quadrilaterals (4, 2)."""
    (ax0, ay0), (ax1, ay1) = a.min(axis=0), a.max(axis=0)
    (bx0, by0), (bx1, by1) = b.min(axis=0), b.max(axis=0)
    inter = max(0.0, min(ax1, bx1) - max(ax0, bx0)) * max(0.0, min(ay1, by1) - max(ay0, by0))
    union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter
    return float(inter / union) if union > 0 else 0.0


def _height(quad: np.ndarray) -> float:
    """A quadrilateral's (4, 2) height: the mean length of its left and right sides."""
    quad = np.asarray(quad, np.float32)
    return float((np.linalg.norm(quad[3] - quad[0]) + np.linalg.norm(quad[2] - quad[1])) / 2)


@cache
def _detector_parts(runtime: str = "onnxruntime") -> tuple[ort.InferenceSession, ort.InferenceSession]:
    """The detector (subnormal weights flushed) cut in two, in memory: (backbone session, head session)
    on ``runtime`` (:func:`textinplace.text.onnx_models.session`)."""
    model = shipped_model(DETECTOR_FILE)
    extractor = onnx.utils.Extractor(model)
    input_name = model.graph.input[0].name
    output_name = model.graph.output[0].name
    backbone = extractor.extract_model([input_name], list(STAGE_OUTPUTS))
    head = extractor.extract_model(list(STAGE_OUTPUTS), [output_name])
    return session(backbone, runtime), session(head, runtime)


@cache
def _whole_detector(runtime: str = "onnxruntime") -> ort.InferenceSession:
    """The detector (subnormal weights flushed) as one session on ``runtime``: input -> text probability map."""
    return session(shipped_model(DETECTOR_FILE), runtime)


class PPOCRDetector:
    """The PP-OCRv6 DB text detector: :meth:`backbone` (M1) then :meth:`probability` where the stage maps
    are shared, else :meth:`whole_probability`; then :meth:`boxes`.

    Args:
        long_side: the network input's longer side (pixels, rounded to a multiple of 32).
        thresh, box_thresh, unclip_ratio, dilation: DB post-processing (rapidocr's defaults 0.3, 0.5, 1.6,
            dilated text regions, as :class:`textinplace.config.ModelConfig`).
        normalisation: ``half`` ((v/255 - 0.5)/0.5, rapidocr's) or ``imagenet`` ((v/255 - mean)/std with
            PaddleOCR's ImageNet mean and std applied to the B, G, R channels in that order, as the
            model's own ``inference.yml`` asks).
        coarse_side: 0, or the longer side of a first pass over the whole frame: :meth:`regional_probability`
            then runs the ``long_side`` pass only on the regions where that pass's probability exceeds
            ``coarse_thresh`` (plates are small in a corridor frame).
        runtime: ``onnxruntime`` or ``openvino`` (:class:`textinplace.config.ModelConfig`'s ``det_runtime``).
    """

    def __init__(
        self,
        long_side: int = 960,
        thresh: float = 0.3,
        box_thresh: float = 0.5,
        unclip_ratio: float = 1.6,
        dilation: bool = True,
        normalisation: str = "half",
        coarse_side: int = 0,
        coarse_thresh: float = 0.1,
        runtime: str = "onnxruntime",
    ):
        from rapidocr.ch_ppocr_det.utils import DBPostProcess

        if normalisation not in NORMALISATIONS:
            raise ValueError(f"detector normalisation {normalisation!r}: expected one of {sorted(NORMALISATIONS)}")
        if coarse_side < 0 or (coarse_side and coarse_side >= long_side):
            raise ValueError(f"coarse detector side {coarse_side}: expected 0 (off) or under the side {long_side}")
        self.long_side, self.runtime = long_side, checked_runtime(runtime, "detector runtime")
        self.coarse_side, self.coarse_thresh = coarse_side, coarse_thresh
        self._mean, self._std = NORMALISATIONS[normalisation]
        self._post = DBPostProcess(
            thresh=thresh,
            box_thresh=box_thresh,
            max_candidates=1000,
            unclip_ratio=unclip_ratio,
            score_mode="fast",
            use_dilation=dilation,
        )

    @classmethod
    def for_model(cls, model: ModelConfig) -> PPOCRDetector:
        """The detector with ``model``'s side, normalisation and DB settings."""
        return cls(
            model.det_side,
            model.det_thresh,
            model.det_box_thresh,
            model.det_unclip_ratio,
            model.det_dilation,
            model.det_normalisation,
            model.det_coarse_side,
            runtime=model.det_runtime,
        )

    def prepare(self, image: np.ndarray, long_side: int | None = None) -> np.ndarray:
        """RGB uint8 (H, W, 3) -> the network input (1, 3, H', W') at ``long_side`` (None: the detector's):
        BGR, normalised."""
        return self._normalise(resize_long_side(image, long_side or self.long_side, multiple=32))

    def _normalise(self, rgb: np.ndarray) -> np.ndarray:
        """RGB uint8 (H, W, 3) -> (1, 3, H, W): BGR, (v / 255 - mean) / std, computed in place."""
        import cv2

        bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR).astype(np.float32)
        bgr /= 255.0
        bgr -= self._mean
        bgr /= self._std
        return np.ascontiguousarray(bgr.transpose(2, 0, 1))[None]

    def regional_probability(self, image: np.ndarray, coarse_side: int = 0) -> np.ndarray:
        """Coarse to fine: the probability map (1, 1, H', W') at ``long_side``, computed only on the regions a
        pass at ``coarse_side`` (0: the detector's) finds text in (zero elsewhere); the whole ``long_side``
        pass when those regions cover most of the frame.

        Regions are the coarse map's connected components above ``coarse_thresh``, scaled to ``long_side``,
        padded by ``REGION_PAD`` pixels of context, snapped to the network's 32-pixel grid and merged where
        they overlap; each is read from the frame resized to ``long_side``, so its map is the whole pass's
        map up to the context beyond the padding.
        """
        import cv2

        coarse_side = coarse_side or self.coarse_side
        if not 0 < coarse_side < self.long_side:
            raise ValueError(
                f"coarse detector side {coarse_side}: expected a side under the detector's {self.long_side}"
            )
        fine = resize_long_side(image, self.long_side, multiple=32)
        coarse = self.whole_probability(self.prepare(image, coarse_side))[0, 0]
        count, _, stats, _ = cv2.connectedComponentsWithStats((coarse > self.coarse_thresh).astype(np.uint8))
        height, width = fine.shape[:2]
        scale_y, scale_x = height / coarse.shape[0], width / coarse.shape[1]
        regions = []
        for x, y, w, h, _ in stats[1:count]:
            x0, y0 = _grid_down(x * scale_x - REGION_PAD), _grid_down(y * scale_y - REGION_PAD)
            x1, y1 = _grid_up((x + w) * scale_x + REGION_PAD, width), _grid_up((y + h) * scale_y + REGION_PAD, height)
            regions.append((x0, y0, x1, y1))
        regions = _merge_boxes(regions)
        if sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in regions) > FULL_PASS_SHARE * width * height:
            return self.whole_probability(self._normalise(fine))
        canvas = np.zeros((1, 1, height, width), np.float32)
        for x0, y0, x1, y1 in regions:
            part = self.whole_probability(self._normalise(fine[y0:y1, x0:x1]))
            np.maximum(canvas[..., y0:y1, x0:x1], part, out=canvas[..., y0:y1, x0:x1])
        return canvas

    def backbone(self, network_input: np.ndarray) -> list[np.ndarray]:
        """(1, 3, H, W) -> four stage maps (1, C, H/s, W/s) for C = 48, 96, 192, 384 and s = 4, 8, 16, 32."""
        backbone, _ = _detector_parts(self.runtime)  # built at first use: a process that never reads builds none
        return run_model(backbone, {backbone.get_inputs()[0].name: network_input})

    def probability(self, stages: list[np.ndarray]) -> np.ndarray:
        """Four stage maps -> the text probability map (1, 1, H, W) at the network input's size."""
        _, head = _detector_parts(self.runtime)
        return run_model(head, dict(zip(STAGE_OUTPUTS, stages)))[0]

    def whole_probability(self, network_input: np.ndarray) -> np.ndarray:
        """(1, 3, H, W) -> the text probability map (1, 1, H, W), the whole detector in one session: equal to
        ``probability(backbone(network_input))`` when the stage maps are not needed."""
        whole = _whole_detector(self.runtime)
        return run_model(whole, {whole.get_inputs()[0].name: network_input})[0]

    def boxes(self, probability: np.ndarray, image_size: tuple[int, int]) -> tuple[np.ndarray, list[float]]:
        """Quadrilaterals (N, 4, 2) in the original image's pixels (``image_size`` = (width, height))."""
        boxes, scores = self._post(probability, (image_size[1], image_size[0]))
        if len(boxes) == 0:
            return np.zeros((0, 4, 2), np.float32), []
        return np.asarray(boxes, np.float32), list(scores)


REGION_PAD = 64  # pixels of context at the fine side around each coarse region
FULL_PASS_SHARE = 0.6  # regions over this share of the frame: one whole pass is cheaper than the crops


def _grid_down(value: float) -> int:
    """A region's start on the network's 32-pixel grid, at least 0."""
    return max(0, int(np.floor(value / 32)) * 32)


def _grid_up(value: float, limit: int) -> int:
    """A region's end on the network's 32-pixel grid, at most ``limit`` (a multiple of 32)."""
    return min(limit, int(np.ceil(value / 32)) * 32)


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _merge_boxes(boxes: list[tuple[int, int, int, int]]) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1) with every overlapping pair replaced by its union, until none overlap.

    Each box in turn swallows the merged boxes it overlaps (again as it grows), so those stay disjoint."""
    merged: list[tuple[int, int, int, int]] = []
    for box in boxes:
        while hit := next((m for m in merged if _overlap(m, box)), None):
            merged.remove(hit)
            box = (min(box[0], hit[0]), min(box[1], hit[1]), max(box[2], hit[2]), max(box[3], hit[3]))
        merged.append(box)
    return merged


def crop_quad(image: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """The rectified crop of a quadrilateral (4, 2) from an (H, W, 3) image; tall crops turned upright."""
    from rapidocr.utils.process_img import get_rotate_crop_image

    return get_rotate_crop_image(image, np.asarray(quad, np.float32))


DIRECTION_WIDTH = 192  # the direction classifier's input: 48 x 192, prepared as the recogniser's
DIRECTION_THRESH = 0.9  # rapidocr's: a crop is turned when "180" has more confidence than this


@cache
def _direction_session() -> ort.InferenceSession:
    return session(shipped_model(DIRECTION_FILE))


def upright_lines(bgr: np.ndarray, quads: np.ndarray, crops: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """rapidocr's direction classifier over line crops: each crop it finds upside down (confidence over
    :data:`DIRECTION_THRESH`) is cut again from the BGR (H, W, 3) image with its quad's (4, 2) corners
    rotated by two, i.e. turned 180 degrees, so that the words' boxes follow the reading order.

    Returns:
        (quads (N, 4, 2), crops): the inputs with the turned lines replaced.
    """
    batch, _ = prepare_crops(crops, DIRECTION_WIDTH)  # height 48, (v/255 - 0.5)/0.5, zeros to the right
    direction = _direction_session()
    upside_down = run_model(direction, {direction.get_inputs()[0].name: batch})[0][:, 1] > DIRECTION_THRESH
    quads = np.array(quads, np.float32)
    crops = list(crops)
    for row in np.flatnonzero(upside_down):
        quads[row] = quads[row][[2, 3, 0, 1]]
        crops[row] = crop_quad(bgr, quads[row])
    return quads, crops


def _text_boxes(texts, scores: list[float], words, quads: np.ndarray) -> list[tuple[float, list[TextBox]]]:
    """Per line (confidence, its TextBox), or (confidence, one TextBox per word) when ``words`` are given."""
    if words is None:
        return [(s, [TextBox(str(t), s, _quad(q))]) for t, s, q in zip(texts, scores, quads)]
    return [(s, [TextBox(str(w), float(c), _quad(b)) for w, c, b in line]) for s, line in zip(scores, words)]


def _quad(points) -> tuple[tuple[float, float], ...]:
    return tuple((float(x), float(y)) for x, y in np.asarray(points, np.float32).reshape(4, 2))


class TextSpotter:
    """Detector boxes -> rectified crops -> recognised strings (one per word with ``split_words``).

    Call :meth:`spot` with an image, and with the detector's probability map when the shared backbone
    has already produced it (the ``ppocr`` configuration); otherwise the detector runs on its own.
    A line is kept when the recogniser's confidence reaches ``min_score``; with ``trim_punctuation`` its
    texts lose the punctuation at their ends (:func:`textinplace.text.normalize.trim_edge_punctuation`);
    with ``direction`` the lines the direction classifier finds upside down are turned first
    (:func:`upright_lines`); ``rec_runtime``: what runs the shipped recogniser (``ModelConfig.rec_runtime``).
    """

    def __init__(
        self,
        detector: PPOCRDetector,
        min_score: float = 0.5,
        split_words: bool = True,
        branch=None,
        trim_punctuation: bool = True,
        direction: bool = False,
        rec_runtime: str = "onnxruntime",
    ):
        self.detector = detector
        self.min_score = min_score
        self.split_words = split_words
        self.branch = branch  # a trained textinplace.text.bridge.TextBranch, or None for the recogniser as is
        self.trim_punctuation = trim_punctuation
        self.direction = direction
        self.rec_runtime = checked_runtime(rec_runtime, "recogniser runtime")

    @classmethod
    def from_config(cls, model, detector: PPOCRDetector) -> TextSpotter:
        """The spotter a :class:`textinplace.config.ModelConfig` asks for (its text branch loaded)."""
        from textinplace.text.bridge import load_text_branch

        branch = load_text_branch(model.text_branch, model.text_weights)
        return cls(
            detector,
            model.rec_min_score,
            model.split_words,
            branch,
            model.trim_punctuation,
            model.rec_direction,
            model.rec_runtime,
        )

    def spot(
        self,
        image: np.ndarray,
        probability: np.ndarray | None = None,
        stages: list[np.ndarray] | None = None,
        coarse_side: int = 0,
    ) -> list[TextBox]:
        """Read the texts of an RGB uint8 (H, W, 3) image; ``stages``: its detector-backbone maps if known;
        ``coarse_side``: read coarse to fine from a first pass at this side (0: as the detector is set)."""
        return line_words(self.read_lines(image, probability, stages, coarse_side))

    def read_lines(
        self,
        image: np.ndarray,
        probability: np.ndarray | None = None,
        stages: list[np.ndarray] | None = None,
        coarse_side: int = 0,
        carried: Sequence[ReadLine] = (),
        line_width: int = MIN_WIDTH,
    ) -> list[ReadLine]:
        """Every detected line with the words :meth:`spot` keeps of it (none for a line read with less
        confidence than ``min_score``: carried all the same, so it is not read again while it stays as
        small). ``carried``: lines read in an earlier frame and moved into this one
        (:func:`textinplace.text.carry.follow`); a detected line that one of them covers
        (:func:`carried_line`) takes its words without being read again. ``line_width``: the narrowest
        recogniser input a line is read at (:func:`~textinplace.text.recognizer.read_crops`'s ``min_width``)."""
        needs_stages = self.branch is not None and self.branch.bridge is not None
        if probability is None and (coarse_side or self.detector.coarse_side) and not needs_stages:
            probability = self.detector.regional_probability(image, coarse_side)
        elif needs_stages and stages is None:
            stages = self.detector.backbone(self.detector.prepare(image))
            probability = self.detector.probability(stages)
        elif probability is None:
            probability = self.detector.whole_probability(self.detector.prepare(image))
        detected, _ = self.detector.boxes(probability, (image.shape[1], image.shape[0]))
        known = [carried_line(quad, carried) for quad in detected]
        quads = detected[[i for i, line in enumerate(known) if line is None]]
        lines = [line for line in known if line is not None]
        if not len(quads):
            return lines
        bgr = np.ascontiguousarray(image[:, :, ::-1])
        crops = [crop_quad(bgr, q) for q in quads]
        if self.direction:
            quads, crops = upright_lines(bgr, quads, crops)
        if self.branch is None:
            probabilities = partial(shipped_probabilities, runtime=self.rec_runtime)
        else:
            probabilities = self._branch_probabilities(quads, stages, (image.shape[1], image.shape[0]))
        clean = trim_edge_punctuation if self.trim_punctuation else str.strip
        read = _text_boxes(*read_crops(crops, quads, self.split_words, probabilities, line_width), quads)
        for quad, (line_score, words) in zip(quads, read):  # a line read below min_score is kept without words
            kept = [TextBox(text, box.score, box.quad) for box in words if (text := clean(box.text))]
            words = tuple(kept) if line_score >= self.min_score else ()
            lines.append(ReadLine(_quad(quad), float(line_score), words, _height(quad)))
        return lines

    def _branch_probabilities(self, quads, stages, image_size) -> ProbabilityFn:
        """The recogniser's probabilities through the adapter (and the bridge, on the detector's ``stages``)."""
        from textinplace.text.bridge import branch_probabilities, reading_quads, stage_maps

        maps = reading = None
        if self.branch.bridge is not None:
            maps = stage_maps(stages)
            network_size = (stages[0].shape[3] * 4, stages[0].shape[2] * 4)
            reading = reading_quads(quads, network_size, image_size)
        return branch_probabilities(self.branch, maps, reading)


def finds_text(detector: PPOCRDetector, image: np.ndarray) -> bool:
    """The paper's query rule: does the detector find any text box in the RGB (H, W, 3) image?"""
    probability = detector.whole_probability(detector.prepare(image))
    return len(detector.boxes(probability, (image.shape[1], image.shape[0]))[0]) > 0
