"""One typed configuration for the whole pipeline, and the fingerprint a map is tied to."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, get_args

BackboneName = Literal["ppocr", "effnet", "resnet50"]
AggregatorName = Literal["gem", "boq", "linear", "conv"]
FilterName = Literal["digits", "idf", "llm"]
ScoreName = Literal["paper", "chars", "fuzzy"]
TextBranchName = Literal["off", "adapter", "bridge"]
NormalisationName = Literal["half", "imagenet"]
RuntimeName = Literal["onnxruntime", "openvino"]
RUNTIMES: tuple[str, ...] = get_args(RuntimeName)
AlternativesName = Literal["frame", "fused"]
ReadPolicyName = Literal["always", "every", "belief", "map", "map-belief"]
ReadAheadName = Literal["off", "decide", "start"]
ReadCoarseFramesName = Literal["upscaled", "all"]


@dataclass(frozen=True)
class ModelConfig:
    """What turns an image into a descriptor and texts. Changing any field invalidates a map.

    Attributes:
        backbone: ``ppocr`` (PP-OCRv6 detector backbone shared by both branches), ``effnet``
            (EfficientNet-Lite0 for VPR + the separate PP-OCR spotter) or ``resnet50`` (the authors'
            layout, needs ``checkpoint``).
        aggregator: ``gem`` (training-free) or ``boq`` (Bag-of-Queries, needs trained weights); ``linear``
            and ``conv`` name the lighter trained heads of :mod:`textinplace.vpr.heads` (from a checkpoint).
        checkpoint: a VPR-branch checkpoint file (a TextInPlace/BoQ state dict), or None.
        vpr_side: the longer image side the VPR branch sees (``effnet``, ``resnet50``); the shared
            ``ppocr`` backbone sees ``det_side`` for both branches.
        det_side: the longer image side the text detector sees (rounded to a multiple of 32).
        det_thresh, det_box_thresh, det_unclip_ratio: DB post-processing of the detector.
        rec_min_score: text lines read with a lower confidence are dropped.
        split_words: store one text per word ("ROOM", "401") rather than per detected line.
        text_branch: ``off`` (the shipped recogniser as is), ``adapter`` or ``bridge`` (adapter + bridge
            on the detector's features), see :mod:`textinplace.text.bridge`.
        text_weights: the trained adapter/bridge file (``textinplace train-text``); None = the weights
            inside the package for ``text_branch``.
        det_dilation: dilate the detector's text regions before taking boxes (rapidocr's DB
            post-processing). Off reads more words (ICDAR 2015 dev end-to-end h-mean +1.5, detection
            +2.8) but localised no better: stream R@1 fell 1.4-3.4 points on IE Tower dev and the
            rendered walks (RESULTS.md, round 5), so it stays on.
        det_normalisation: the detector input's normalisation, ``half`` ((v/255 - 0.5)/0.5, rapidocr's)
            or ``imagenet`` (the model's own inference config); it changes the ``ppocr`` backbone's features.
        det_coarse_side: 0, or coarse to fine reading: a detector pass at this side over the whole frame,
            then the ``det_side`` pass only where it finds text (the separate spotter; the shared ``ppocr``
            backbone's detector already runs on M1's full pass).
        trim_punctuation: store texts without the punctuation at their ends ("Shops," -> "Shops"); a
            word that is only punctuation is dropped. Matching ignores punctuation anyway; the stored
            words are then the ICDAR annotators' words (end-to-end h-mean +1).
        rec_direction: turn the line crops that rapidocr's direction classifier (PP-OCR mobile v2.0, 0 or
            180 degrees) finds upside down before reading them. Off: on ICDAR 2015 dev it reads less
            with the default's boxes (end-to-end h-mean 53.4 -> 52.9; RESULTS.md, "Round 6").
        det_runtime: what runs the text detector (and so the shared ``ppocr`` backbone): ``openvino``
            (OpenVINO's CPU plugin at its own precision: bfloat16 on a CPU with AMX or AVX-512 BF16, where
            it reads a frame in 0.66x the time at the same ICDAR 2015 h-mean and localises as well on IE
            Tower; float32 elsewhere, where it is no faster; :class:`textinplace.text.onnx_models.OpenVINOSession`)
            or ``onnxruntime`` (float32; maps made before round 12).
        vpr_runtime: the same choice for the ``effnet`` VPR network; ``onnxruntime``: in bfloat16 the
            text-free corridor loses 2 of 111 queries (RESULTS.md, round 12).
        rec_runtime: the same choice for the recogniser (the detected lines -> strings); ``onnxruntime``:
            in bfloat16 it reads ICDAR 2015 in 0.73x the time but less (end-to-end 53.6 -> 52.9) and IE
            Tower's gated streams lose 2-5 queries (RESULTS.md, round 13).
    """

    backbone: BackboneName = "effnet"
    aggregator: AggregatorName = "gem"
    checkpoint: str | None = None
    vpr_side: int = 640
    det_side: int = 960
    det_thresh: float = 0.3
    det_box_thresh: float = 0.5
    det_unclip_ratio: float = 1.6
    rec_min_score: float = 0.5
    split_words: bool = True
    text_branch: TextBranchName = "off"
    text_weights: str | None = None
    det_dilation: bool = True
    det_normalisation: NormalisationName = "half"
    det_coarse_side: int = 0
    trim_punctuation: bool = True
    rec_direction: bool = False
    det_runtime: RuntimeName = "openvino"
    vpr_runtime: RuntimeName = "onnxruntime"
    rec_runtime: RuntimeName = "onnxruntime"

    def text_settings(self) -> dict[str, Any]:
        """The fields the texts of an image depend on: two configurations that agree here (and differ only
        in the VPR head: aggregator, checkpoint, vpr_side) read the same texts with the same stage split."""
        return {f: getattr(self, f) for f in TEXT_FIELDS}

    def fingerprint(self) -> str:
        """A short hash of every field and of the checkpoint's and text weights' bytes."""
        payload = asdict(self)
        if self.checkpoint:
            payload["checkpoint"] = _file_digest(checkpoint_file(self.checkpoint))
        del payload["text_branch"], payload["text_weights"]  # maps made before the text branch keep their hash
        for name, value in BEFORE_READING_SETTINGS.items():  # and maps made before these settings keep theirs
            if payload[name] == value:
                del payload[name]
        if self.text_branch != "off":
            payload["text_branch"] = [
                self.text_branch,
                _file_digest(text_weights_path(self.text_branch, self.text_weights)),
            ]
        blob = json.dumps(payload, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """The inverse of ``dataclasses.asdict``; unknown fields raise ValueError. A dict saved before the
        reading settings below existed gets the values it was made with."""
        return cls(**{**BEFORE_READING_SETTINGS, **_known_fields(cls, data, "model")})


TEXT_FIELDS = (
    "backbone",
    "det_side",
    "det_thresh",
    "det_box_thresh",
    "det_unclip_ratio",
    "rec_min_score",
    "split_words",
    "text_branch",
    "text_weights",
    "det_dilation",
    "det_normalisation",
    "det_coarse_side",
    "trim_punctuation",
    "rec_direction",
    "det_runtime",
    "rec_runtime",
)
BEFORE_READING_SETTINGS = {
    "det_dilation": True,
    "det_normalisation": "half",
    "det_coarse_side": 0,
    "trim_punctuation": False,
    "rec_direction": False,
    "det_runtime": "onnxruntime",
    "vpr_runtime": "onnxruntime",
    "rec_runtime": "onnxruntime",
}  # what maps without them used


@dataclass(frozen=True)
class LLMConfig:
    """An OpenAI-compatible chat-completions endpoint (OpenAI, Ollama, vLLM, llama.cpp server).

    Unset fields are read from ``TEXTINPLACE_LLM_BASE_URL``, ``TEXTINPLACE_LLM_MODEL`` and
    ``TEXTINPLACE_LLM_API_KEY`` (then ``OPENAI_API_KEY``).
    """

    base_url: str | None = None
    model: str | None = None
    api_key: str | None = None
    timeout_s: float = 20.0

    def resolved(self) -> LLMConfig:
        return replace(
            self,
            base_url=self.base_url or os.environ.get("TEXTINPLACE_LLM_BASE_URL", "https://api.openai.com/v1"),
            model=self.model or os.environ.get("TEXTINPLACE_LLM_MODEL", "gpt-4o-mini"),
            api_key=self.api_key or os.environ.get("TEXTINPLACE_LLM_API_KEY") or os.environ.get("OPENAI_API_KEY"),
        )


@dataclass(frozen=True)
class RerankConfig:
    """How the top-K are re-ranked by text; query-time only, a map does not depend on it.

    Attributes:
        top_k: candidates retrieved by the VPR branch and re-ranked (the paper's K = 100).
        filters: applied in order to both sides' texts; ``digits`` is the paper's rule.
        score: ``paper`` (|Tq & Tdb| / |Tq|), ``chars`` (the authors' length-weighted code) or
            ``fuzzy`` (rapidfuzz similarity, tolerant of OCR errors).
        fix_confusions: map O/I/l/S/B to 0/1/1/5/8 inside number-like strings before matching.
        idf_min_purity, idf_max_places: with the ``idf`` filter, a text is dropped when less than this
            share of the map images showing it lie on one floor, or when it is seen at more distinct
            places (floor and 10 m cell) than this.
        fuzzy_min_ratio: with ``fuzzy``, string pairs below this similarity (0-100) count as no match.
        min_text_score: texts read with a lower recogniser confidence take no part in re-ranking
            (both sides; OCR noise on texture reads as "0", "00", "1" at low confidence).
        bare_number_min_score: the same for a number alone of one or two digits ("4", "04", the
            commonest misreading and the one a floor sign reads as): it takes part only when read at
            least this surely (chosen on the IE Tower tune floors, RESULTS.md round 15; 0: as any text).
        floor_weight: weight of the map-learned floor evidence (:mod:`textinplace.text.floors`) added
            to each candidate's text score; 0 (with ``StreamConfig.first_frame_belief`` off) gives the
            paper's re-ranking.
        floor_numbering: the floor evidence also learns how the map numbers its rooms (floor minus a
            room number's leading digits), so a room number whose hundreds the map never showed still
            points to its floor (:class:`~textinplace.text.floors.FloorEvidence`).
        floor_signs: weight (0-1; 0: off) of a text that reads as a floor sign ("5", "Level 5", "B2")
            naming a floor of the map: it points to that floor before what the map's statistics say of
            it (:func:`~textinplace.text.floors.floor_sign`).
        floor_signs_mirrored: a bare number read as a floor sign ("4") points to both floor 4 and
            basement 4 where the map has both, equally (a plaque's "B" or minus is easily lost).
    """

    top_k: int = 100
    filters: tuple[FilterName, ...] = ("digits",)
    score: ScoreName = "chars"
    fix_confusions: bool = True
    idf_min_purity: float = 0.8
    idf_max_places: int = 10
    fuzzy_min_ratio: float = 80.0
    min_text_score: float = 0.7
    bare_number_min_score: float = 0.99
    floor_weight: float = 0.5
    floor_numbering: bool = False
    floor_signs: float = 1.0
    floor_signs_mirrored: bool = True
    llm: LLMConfig = field(default_factory=LLMConfig)


IndexName = Literal["flat", "ivfpq", "hnsw"]


@dataclass(frozen=True)
class IndexConfig:
    """How a map searches its descriptors; recorded in the map, never part of the model's fingerprint
    (descriptors and texts stay valid when only this changes: ``textinplace map convert``).

    Attributes:
        kind: ``flat`` (exact ``IndexFlatL2``, every descriptor in memory), ``ivfpq`` (OPQ rotation +
            inverted lists + product-quantised codes) or ``hnsw`` (OPQ + an HNSW graph over PQ codes).
            The compressed kinds keep the full float32 descriptors on disk, memory-mapped, and re-rank
            their short list exactly from them.
        code_bytes: bytes of PQ code per image (sub-quantisers of 8 bits); a multiple of 4 (OPQ output).
        nlist: ``ivfpq`` inverted lists; 0 chooses about 4 * sqrt(n) at training (at most n / 39).
        nprobe: ``ivfpq`` lists visited per query.
        hnsw_m: ``hnsw`` neighbours per node.
        ef_search: ``hnsw`` breadth of the search.
        shortlist: candidates taken from the compressed index per wanted neighbour, re-ranked exactly.
        min_train: the compressed kinds train once the map holds this many descriptors; a smaller map is
            searched exactly (as ``flat``), with a warning.
        max_train: at most this many descriptors (an even sample) train the quantisers.
        opq_iterations: OPQ rotation updates while training (faiss's default of 50 takes minutes on 2 cores).
    """

    kind: IndexName = "flat"
    code_bytes: int = 64
    nlist: int = 0
    nprobe: int = 64
    hnsw_m: int = 32
    ef_search: int = 128
    shortlist: int = 16
    min_train: int = 1000
    max_train: int = 20_000
    opq_iterations: int = 8

    def __post_init__(self):
        if self.kind not in ("flat", "ivfpq", "hnsw"):
            raise ValueError(f"index kind {self.kind!r}: choose flat, ivfpq or hnsw")
        if self.code_bytes < 4 or self.code_bytes % 4:
            raise ValueError(f"index code_bytes={self.code_bytes}: expected a positive multiple of 4")
        if self.min_train < 256:
            raise ValueError(f"index min_train={self.min_train}: PQ needs at least 256 descriptors to train")
        for name in ("nprobe", "hnsw_m", "ef_search", "shortlist", "opq_iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"index {name}={getattr(self, name)}: expected a positive integer")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> IndexConfig:
        """The inverse of ``dataclasses.asdict``; unknown fields raise ValueError."""
        return cls(**_known_fields(cls, data, "index"))


@dataclass(frozen=True)
class StreamConfig:
    """How a stream of frames is fused (:mod:`textinplace.stream`); query-time only, like re-ranking.

    Attributes:
        floor_change_per_s: probability per second that the camera changes floor (lift, stairs); the
            floor belief's transition spreads that mass evenly over the other floors.
        floor_forget_after_s: a stream with no frame for more than this many seconds (the camera off
            during a lift or stair ride) starts its floor belief over from the even prior; 0: never. Not
            where the frames give the camera's height (below): that tells whether it changed floor.
        floor_height_m: with frames that give the camera's height (a robot's odometry z, a barometer:
            :meth:`~textinplace.stream.Stream.push`'s ``height_m``), the height of one storey: a height
            change of n storeys moves the floor belief n floors up or down (:func:`~textinplace.fusion.climb`).
        height_error_m: the error of a height change between two frames (metres).
        vpr_temperature: softmax temperature over the top-K's cosine similarities that turns them into
            each floor's share of the frame's VPR evidence (lower trusts the nearest images more).
        vpr_floor_floor: the least likelihood any floor keeps from one frame's VPR evidence (0-1), so a
            single confusing frame cannot rule a floor out.
        text_strength: how strongly the map-learned floor evidence of a frame's texts moves the belief
            (likelihood ``exp(text_strength * vote)``); 8 since round 13, chosen on the IE Tower tune
            floors' whole walks against the all-floor gallery (4 before, chosen against the tune floors only).
        belief_weight: weight of the floor belief (after the current frame; for a stream's first frame,
            before it) added to each candidate's score; 0 switches the belief out of the ranking.
        alternatives: what follows the fused answer in the ranked list: ``frame`` (the frame's own
            re-ranked order, as one-frame localisation ranks it: a hedge over floors) or ``fused`` (the
            fused order, which lists every candidate on the believed floor first, so that a wrong belief
            empties the whole top-K). The answer, and so Recall@1, is the same either way.
        text_memory_s: texts read in the last this many seconds join the current frame's texts.
        text_half_life_s: a carried text's weight halves every this many seconds (the current frame's is 1).
        place_radius_m: for the confidence, candidates within this distance of the top answer agree with it.
        sequence_weight: weight of the place consistency along the stream (the recent frames' top-K near
            each candidate); 0 switches it off.
        sequence_radius_m: how far a recent frame's retrieved images may lie from a candidate to support it.
        first_frame_belief: rank a single frame (and a stream's first) with its own floor posterior
            (its top-K's similarity mass per floor and its texts' floor votes) as a stream ranks later
            frames; off: with the uniform belief before it, i.e. by its text scores alone.
        read_policy: when a stream's frame is read (the text branch, most of a frame's cost): ``always``,
            ``every``: every ``read_every``-th frame (and a stream's first; carried texts fill the gaps),
            or ``belief``: not while the floor belief is at least ``read_confidence`` and the frame's own
            VPR top-1 lies on the believed floor, but at least every ``read_every``-th frame (a stream's
            first frame, and any frame after an uncertain or changing belief, are read), or ``map``: only
            when one of the frame's ``read_neighbours`` nearest map images shows a text the re-ranking
            uses (with the digits filter: a number), but at least every ``read_every``-th frame: where
            the map shows no door plate, the frame is unlikely to show one (a stream's first is read), or
            ``map-belief``: only when both would read it (the map shows a number near and the belief is
            unsure or disagrees with the frame's VPR top-1), at least every ``read_every``-th frame.
        read_confidence: with ``belief``, the belief at or above which a frame may go unread.
        read_coarse_side: 0, or a stream reads its frames coarse to fine (its first: ``read_coarse_first``):
            a detector pass at this side finds the text regions and the model's detector side reads only
            them (the map and single frames are read as the model says; a side not under the detector's:
            in full).
        read_coarse_frames: which of those frames: ``upscaled``, only a frame the detector enlarges (its
            longer side under the detector's; a 640x480 camera's at 960: the coarse pass sees it at close
            to its own resolution), while a frame it keeps or reduces is read in full (its small plates
            would be lost in a pass at a fraction of its pixels), or ``all`` (:meth:`coarse_side_for`).
        read_coarse_first: a stream's first frame is read coarse to fine too (where ``read_coarse_frames``
            sends its size; round 18); off, it is read in full, so that a stream's first answer is exactly the
            single frame's.
        read_line_width: the narrowest recogniser input (pixels wide at its 48-pixel height) a stream
            frame's text line is read at: 320 pads a short line with zeros to rapidocr's 48 x 320, as the
            map and single frames are always read; less reads a short line (a door plate: ~100-150
            pixels) at about its own width, in less time, but reads differently: at 128 a rendered
            frame's coarse-to-fine read takes 0.69x the time and the streams lose 1-3 queries on IE Tower
            and the rendered walks (``benchmarks/stream_cost.py``; RESULTS.md, round 20), so 320 stays.
        read_carry: a read frame takes over the lines of the stream's last read frame that it shows again
            (tracked by optical flow, :mod:`textinplace.text.carry`) instead of reading them again, and a
            frame whose whole view has not moved is not read at all: its lines are the last read frame's.
        read_interval_s: under any policy, no frame within this many seconds of the stream's last read
            frame is read (its texts carried from that frame fill the gap): what a stream reads then depends
            on the time walked, not on the camera's frame rate. 0: no such limit.
        read_ahead: how a gated stream's read frame gets its text branch beside its VPR branch instead
            of after it (latency, the service's answers per second): ``off``, after; ``decide``, the read
            is decided from the last frame's retrieval (its nearest map images and VPR top-1) instead of
            its own (the answers change: a plate is known one frame late); ``start``, the text branch
            starts beside the VPR branch when the last frame's retrieval would read, and the frame's own
            retrieval still decides (the answers of ``off``; a started read it does not want is cancelled
            once the retrieval says so, at the CPU it ran beside the VPR branch).
        read_neighbours: with ``map``, how many of the frame's retrieved map images (best first) decide.
        read_every: with ``every``, ``belief`` and ``map``, the longest run of frames between two read ones (1: read
            every frame).
        frame_interval_s: the time step assumed for a frame pushed without a timestamp.
        max_frames: frames kept per stream (bounds the state).
    """

    floor_change_per_s: float = 0.01
    floor_forget_after_s: float = 10.0
    floor_height_m: float = 3.5
    height_error_m: float = 0.5
    vpr_temperature: float = 0.01
    vpr_floor_floor: float = 0.7
    text_strength: float = 8.0
    belief_weight: float = 0.5
    alternatives: AlternativesName = "frame"
    text_memory_s: float = 10.0
    text_half_life_s: float = 5.0
    place_radius_m: float = 10.0
    sequence_weight: float = 0.0
    sequence_radius_m: float = 15.0
    first_frame_belief: bool = False
    read_policy: ReadPolicyName = "map"
    read_confidence: float = 0.9
    read_every: int = 8
    read_neighbours: int = 5
    read_coarse_side: int = 320
    read_coarse_frames: ReadCoarseFramesName = "upscaled"
    read_coarse_first: bool = True
    read_line_width: int = 320
    read_carry: bool = False
    read_interval_s: float = 0.0
    read_ahead: ReadAheadName = "off"
    frame_interval_s: float = 1.0
    max_frames: int = 16

    def __post_init__(self):
        if self.alternatives not in ("frame", "fused"):
            raise ValueError(f"stream alternatives {self.alternatives!r}: choose frame or fused")
        if self.read_policy not in get_args(ReadPolicyName):
            choices = ", ".join(get_args(ReadPolicyName))
            raise ValueError(f"stream read_policy {self.read_policy!r}: choose one of {choices}")
        if self.read_ahead not in get_args(ReadAheadName):
            choices = ", ".join(get_args(ReadAheadName))
            raise ValueError(f"stream read_ahead {self.read_ahead!r}: choose one of {choices}")
        if self.read_neighbours < 1:
            raise ValueError(f"stream read_neighbours must be at least 1, got {self.read_neighbours}")
        if self.read_interval_s < 0:
            raise ValueError(f"stream read_interval_s must be 0 (off) or positive, got {self.read_interval_s}")
        if self.read_every < 1:
            raise ValueError(f"stream read_every must be at least 1, got {self.read_every}")
        if not (self.floor_height_m > 0 and self.height_error_m > 0):
            raise ValueError(
                f"stream floor_height_m ({self.floor_height_m}) and height_error_m ({self.height_error_m}) "
                "must be positive metres"
            )
        if self.read_coarse_side < 0:
            raise ValueError(
                f"stream read_coarse_side must be 0 (off) or a side in pixels, got {self.read_coarse_side}"
            )
        if self.read_line_width < 8:
            raise ValueError(f"stream read_line_width must be at least 8 pixels, got {self.read_line_width}")
        if self.read_coarse_frames not in get_args(ReadCoarseFramesName):
            choices = ", ".join(get_args(ReadCoarseFramesName))
            raise ValueError(f"stream read_coarse_frames {self.read_coarse_frames!r}: choose one of {choices}")

    def coarse_side_for(self, frame_size: tuple[int, int], detector_side: int, first: bool = False) -> int:
        """The coarse pass's side for a stream frame of ``frame_size`` (width, height) pixels under a
        detector of ``detector_side`` (``ModelConfig.det_side``; ``first``: the stream's first frame):
        ``read_coarse_side``, or 0 (read in full) for a first frame without ``read_coarse_first``, where
        ``read_coarse_frames`` keeps the frame out (``upscaled``: its longer side not under the detector's)
        and where the detector's side is no larger than the coarse pass's."""
        if not 0 < self.read_coarse_side < detector_side or (first and not self.read_coarse_first):
            return 0
        if self.read_coarse_frames == "upscaled" and max(frame_size) >= detector_side:
            return 0
        return self.read_coarse_side


@dataclass(frozen=True)
class Config:
    """The whole pipeline: the model (fixed for a map), the re-ranking and the stream fusion (per query),
    and the map's index."""

    model: ModelConfig = field(default_factory=ModelConfig)
    rerank: RerankConfig = field(default_factory=RerankConfig)
    stream: StreamConfig = field(default_factory=StreamConfig)
    index: IndexConfig = field(default_factory=IndexConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def checked_runtime(runtime: str, what: str = "runtime") -> str:
    """``runtime`` when it is one of :data:`RUNTIMES`.

    Raises:
        ValueError: any other name, named as ``what`` (e.g. "detector runtime").
    """
    if runtime not in RUNTIMES:
        raise ValueError(f"{what} {runtime!r}: expected one of {list(RUNTIMES)}")
    return runtime


def num_threads() -> int:
    """Threads for torch (its OpenMP pool) and for each onnxruntime session's intra-op pool (inter-op is
    always one): ``TEXTINPLACE_THREADS`` when set (``textinplace --threads``), else one.

    One thread by default because a robot's CPU is never idle: a pool of N threads waits at every layer
    for its slowest thread. Issue 12 measured one competing process slowing a two-thread query 2.3x and
    a one-thread query 1.2x, one thread being 13 % slower than two on an idle machine; at load 15-20,
    two threads took 5.4x as long as one (RESULTS.md, "Text branch speed"). Raise it only on a machine
    that runs nothing else.

    Raises:
        ValueError: ``TEXTINPLACE_THREADS`` is not a positive integer.
    """
    return _positive_env("TEXTINPLACE_THREADS", 1, "threads")


def num_workers() -> int:
    """Processes that extract images in parallel when a map is built (each with :func:`num_threads`
    threads): ``TEXTINPLACE_WORKERS`` when set (``textinplace --workers``), else the cores this process may
    run on.

    Processes, not threads: one-thread processes never wait for each other, so a busy core slows only its
    own worker (RESULTS.md, "Text branch speed"), while a thread pool waits for its slowest thread at
    every layer.

    Raises:
        ValueError: ``TEXTINPLACE_WORKERS`` is not a positive integer.
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return _positive_env("TEXTINPLACE_WORKERS", cores, "processes")


def _positive_env(name: str, default: int, what: str) -> int:
    """The positive integer in the environment variable ``name``, or ``default`` when it is unset or empty."""
    value = os.environ.get(name, "")
    if not value:
        return default
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"{name}={value!r}: expected a positive number of {what}")
    return int(value)


def cache_dir() -> Path:
    """Where the project keeps what it derives and may derive again (exported models, maps of read-only
    datasets): ``TEXTINPLACE_CACHE`` when set, else ``~/.cache/textinplace``."""
    return Path(os.environ.get("TEXTINPLACE_CACHE") or Path.home() / ".cache" / "textinplace")


WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"  # trained weights shipped inside the package


def checkpoint_file(name_or_path: str) -> Path:
    """A VPR checkpoint by path, or by the name of one shipped in :data:`WEIGHTS_DIR`.

    Raises:
        FileNotFoundError: neither (the message lists the shipped names).
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = WEIGHTS_DIR / f"{name_or_path}.pt"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in WEIGHTS_DIR.glob("*.pt")) if WEIGHTS_DIR.is_dir() else []
    raise FileNotFoundError(
        f"{name_or_path}: no such checkpoint file, nor a shipped one (shipped: {', '.join(names) or 'none'})"
    )


def text_weights_path(mode: str, path: str | Path | None = None) -> Path:
    """The weights file of a text branch: ``path``, else ``textinplace/weights/text_<mode>.pt``.

    Raises:
        FileNotFoundError: no such file (the message says how to train one).
    """
    resolved = Path(path) if path else WEIGHTS_DIR / f"text_{mode}.pt"
    if not resolved.is_file():
        raise FileNotFoundError(
            f"{resolved}: no text-branch weights for {mode!r}; train them with `textinplace train-text` "
            "and pass the file as text_weights, or use text_branch='off'"
        )
    return resolved


def _known_fields(cls: type, data: dict[str, Any], what: str) -> dict[str, Any]:
    unknown = sorted(set(data) - {f.name for f in fields(cls)})
    if unknown:
        raise ValueError(f"unknown {what} settings {unknown}")
    return data


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class ServiceConfig:
    """The localisation service (``textinplace serve``): binding, back-pressure, upload limits, pose output.

    Attributes:
        host, port: where it listens; any host but a loopback address needs a token.
        workers: threads that extract and localise concurrently (each uses ``num_threads()`` threads).
        queue: requests that may wait for a worker; beyond ``workers + queue`` the answer is 503.
        retry_after_s: the Retry-After a 503 carries.
        max_upload_mb: the largest request body accepted (413 beyond).
        max_pixels: PIL's decompression-bomb limit (``Image.MAX_IMAGE_PIXELS``); larger images get 413.
        min_position_std_m: the smallest standard deviation the pose covariance gives x, y and z.
        min_yaw_std_deg: the smallest standard deviation it gives the yaw.
        unknown_variance: the variance of the angles the map does not know (roll, pitch; yaw without headings).
        max_streams: streams kept at once; the least recently used is dropped beyond.
        thumbnail_side: the longer side of the map thumbnails the page shows (px).
        stream: how the service's streams are fused and read (:class:`StreamConfig`); its
            ``floor_height_m`` is also the answers' (:attr:`floor_height_m`).
    """

    host: str = "127.0.0.1"
    port: int = 8000
    workers: int = 1
    queue: int = 8
    retry_after_s: int = 1
    max_upload_mb: float = 20.0
    max_pixels: int = 40_000_000
    min_position_std_m: float = 0.5
    min_yaw_std_deg: float = 5.0
    unknown_variance: float = 1e6
    max_streams: int = 64
    thumbnail_side: int = 320
    stream: StreamConfig = field(default_factory=StreamConfig)

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def floor_height_m(self) -> float:
        """Metres per floor: the pose's z is ``floor * floor_height_m``, and a stream's climbs use it."""
        return self.stream.floor_height_m
