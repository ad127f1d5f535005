"""A robot's stream, not one frame: texts and floor belief carried across the recent frames.

A door plate passed two seconds ago still tells the floor. Per stream this keeps:

- a floor belief, a discrete Bayes filter over the map's floors (over (building, floor) in a map of
  several buildings: walking from one into the other moves it to the other's floors): between frames
  each floor keeps most of its mass and leaks a little to the others (``floor_change_per_s``), after
  a gap longer than ``floor_forget_after_s`` (a ride the camera did not stream) it starts over even,
  and where the frames give the robot's height a ride of n storeys moves it n floors; each frame
  multiplies in its VPR evidence (similarity mass of its top-K per floor) and its texts' map-learned
  floor evidence;
- the texts read in the last seconds, which join the current frame's for re-ranking, weighted down
  with age;
- the recent frames' top-K, for place consistency along the stream (optional, ``sequence_weight``).

The fused score of a candidate is its text score (current and carried texts), the frame's own floor
votes (as one frame), ``belief_weight`` times the floor belief in the candidate's floor and the place
consistency; that score picks the answer, and the list goes on with the frame's own re-ranked order
(``StreamConfig.alternatives``). A stream's first frame is answered exactly as one frame is
(:func:`~textinplace.api.rank_one_frame`: with ``first_frame_belief``, its own floor posterior). Only
texts that tell a floor in this map are carried ("0" misread on texture, "EXIT 2" seen on every floor
are not). With ``read_policy="every"`` only every n-th frame is read; with ``"belief"`` a frame is read
only while the belief is unsure, the frame's VPR disagrees with it, or ``read_every`` frames have gone
unread; with ``"map"`` only where the frame's nearest map images show a text the re-ranking uses
(:meth:`StreamFusion.wants_text`). With ``read_coarse_side`` the frames after the first (with
``read_coarse_first`` the first too) are read coarse to fine (a cheap pass finds the text regions, only
they are read at the detector's side; with ``read_coarse_frames="upscaled"`` only the frames the detector
enlarges); with
``read_carry`` a read frame takes over the lines of the last read frame that it shows again instead of
reading them (:mod:`textinplace.text.carry`); ``read_interval_s`` reads no frame within that many
seconds of the last read one, whatever the camera's frame rate; ``read_line_width`` under 320 reads a
short text line (a door plate) at about its own width instead of padded to rapidocr's 320.

:class:`StreamFusion` is the state without networks (evaluation feeds it retrievals); :class:`Stream`
adds extraction and retrieval through a :class:`~textinplace.api.Localizer`.
"""

from __future__ import annotations

import time
import warnings
from collections import deque
from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from textinplace.api import (
    Extraction,
    Extractor,
    FloorView,
    Localization,
    Localizer,
    Reranker,
    Retrieval,
    StartedRead,
)
from textinplace.config import StreamConfig
from textinplace.fusion import climb, predict, similarity_weights
from textinplace.images import ImageLoadError, load_image
from textinplace.rerank import Reranked, answer_first, rerank
from textinplace.text.carry import CarriedView, follow, thumbnail
from textinplace.text.recognizer import MIN_WIDTH
from textinplace.text.spotter import TextBox, line_words


@dataclass(frozen=True)
class FrameMemory:
    """What a stream keeps of one past frame: its name, time, filtered texts and (K,) top-K indices
    with their (K,) similarity weights."""

    name: str
    timestamp: float
    texts: tuple[str, ...]
    indices: np.ndarray
    weights: np.ndarray

    @property
    def nbytes(self) -> int:
        return self.indices.nbytes + self.weights.nbytes + sum(len(t) for t in self.texts) + len(self.name) + 64

    def renumbered(self, renumbering: np.ndarray) -> FrameMemory:
        """This frame with its top-K given in rows ``renumbering[row]``, the removed ones (-1) left out."""
        rows = renumbering[self.indices]
        return replace(self, indices=rows[rows >= 0], weights=self.weights[rows >= 0])


@dataclass(frozen=True)
class Fused:
    """One frame's fused result: its filtered texts, the re-ranked top-K, the (F,) floor posterior and
    the earlier frames whose texts the top answer matched."""

    query_texts: list[str]
    reranked: Reranked
    posterior: np.ndarray
    support: list[dict]


class StreamFusion:
    """The fusion state of one stream over one map (no networks: feed it each frame's retrieval).

    Args:
        reranker: the map's :class:`~textinplace.api.Reranker` (texts, filters, score, floor evidence).
        view: the map's floors, image floors and positions.
        config: the fusion's settings.
    """

    def __init__(self, reranker: Reranker, view: FloorView, config: StreamConfig | None = None):
        self.reranker = reranker
        self.view = view
        self.config = config or StreamConfig()
        self.reset()

    def reset(self) -> None:
        """Forget everything: a new stream, or a ride the belief should not survive."""
        self.belief = np.full(len(self.view.floors), 1.0 / max(1, len(self.view.floors)))
        self.memory: deque[FrameMemory] = deque(maxlen=self.config.max_frames)
        self.last_timestamp: float | None = None
        self.last_height_m: float | None = None
        self.last_read_timestamp: float | None = None
        self.unread = 0  # frames since the last one read

    def follow(self, reranker: Reranker, view: FloorView, renumbering: np.ndarray | None = None) -> None:
        """Go on over a map that changed: the belief keeps its mass on the floors it knew, a new floor
        starts at an even share. ``renumbering``: (N,) each earlier row's row now, -1 for a removed image
        (the remembered top-Ks are renumbered, removed images dropped); None when the map only grew."""
        if renumbering is not None:
            self.memory = deque((m.renumbered(renumbering) for m in self.memory), maxlen=self.memory.maxlen)
        if view.names != self.view.names or view.floors != self.view.floors:  # by (building, floor): ids may move
            known = dict(zip(self.view.names or self.view.floors, self.belief))
            belief = np.array([known.get(f, 1.0 / len(view.floors)) for f in view.names or view.floors])
            self.belief = belief / belief.sum()
        self.reranker, self.view = reranker, view

    @property
    def nbytes(self) -> int:
        """Bytes held by this stream's state (the belief and the remembered frames)."""
        return self.belief.nbytes + sum(m.nbytes for m in self.memory)

    def next_timestamp(self) -> float:
        """The time of a frame pushed without one: one ``frame_interval_s`` after the last."""
        return 0.0 if self.last_timestamp is None else self.last_timestamp + self.config.frame_interval_s

    def read_known(self, timestamp: float | None = None) -> bool | None:
        """Whether the next frame, taken at ``timestamp``, is read where its retrieval cannot change that
        (:meth:`wants_text`'s first rules: a stream's first frame, the read interval, ``always``,
        ``every``, ``read_every``), None where it depends on the retrieval."""
        config = self.config
        if not self.memory:
            return True
        last = self.last_read_timestamp
        if timestamp is not None and last is not None and timestamp - last < config.read_interval_s:
            return False
        if config.read_policy == "always" or self.unread + 1 >= config.read_every:
            return True
        return False if config.read_policy == "every" else None

    def starts_read(self, timestamp: float | None = None) -> bool:
        """With ``read_ahead="start"`` (and not ``read_carry``), whether the next frame's text branch starts
        before its retrieval: the last frame's retrieval would read it, and the frame's own may still say
        no (a read :meth:`read_known` settles needs no start)."""
        config = self.config
        if config.read_ahead != "start" or config.read_carry or self.read_known(timestamp) is not None:
            return False
        return self.wants_text(None, timestamp)

    def wants_text(self, retrieval: Retrieval | None, timestamp: float | None = None) -> bool:
        """Whether the next frame, with this (K,) ``retrieval``, taken at ``timestamp`` (None: unknown),
        should be read (``config.read_policy``): a stream's first frame always; no frame within
        ``read_interval_s`` of the last one read; then always; with ``every``, every ``read_every``-th
        frame; with ``belief``, unless the belief so far is at least ``read_confidence``, the frame's VPR
        top-1 lies on the believed floor and fewer than ``read_every`` - 1 frames went unread; with
        ``map``, when one of its ``read_neighbours`` nearest map images shows a text the re-ranking uses
        (or ``read_every`` - 1 frames went unread); with ``map-belief``, when both ``map`` and ``belief``
        would read it. With ``read_ahead="decide"`` (or ``retrieval`` None: not known yet) the last
        frame's retrieval stands in for the frame's own."""
        config = self.config
        known = self.read_known(timestamp)
        if known is not None:
            return known
        ahead = retrieval is None or config.read_ahead == "decide"
        indices = self.memory[-1].indices if ahead else retrieval.indices
        if config.read_policy in ("map", "map-belief"):
            shows_text = any(self.reranker.database_texts[i] for i in indices[: config.read_neighbours])
            if config.read_policy == "map" or not shows_text:
                return shows_text
        believed = int(np.argmax(self.belief))
        if self.belief[believed] < config.read_confidence or not len(indices):
            return True
        return int(self.view.image_floors[indices[0]]) != self.view.floors[believed]

    def observe(
        self,
        name: str,
        timestamp: float,
        retrieval: Retrieval,
        texts: Sequence[TextBox],
        reranker: Reranker | None = None,
        read: bool = True,
        height_m: float | None = None,
    ) -> Fused:
        """Fuse one frame: its retrieval (top-K, best first) and the texts read in it.

        ``reranker``: this frame's, instead of the stream's (e.g. the map's without the images an
        evaluation protocol leaves out, :meth:`~textinplace.api.Reranker.without`). ``read``: whether the
        frame was read at all (its ``texts`` are then empty), for :meth:`wants_text`. ``height_m``: the
        camera's height (metres, any fixed origin), when the robot knows it: after a frame that gave one
        too, the belief climbs by their difference in storeys (:func:`~textinplace.fusion.climb`) instead
        of being forgotten after a gap, and after a ride of half a storey or more the frames remembered
        from the floor left (their texts, their places) are dropped.

        Raises:
            ValueError: a timestamp earlier than the last frame's, or a height that is not a finite number
                (the state is left as it was).
        """
        if self.last_timestamp is not None and timestamp < self.last_timestamp:
            raise ValueError(f"{name}: timestamp {timestamp} is earlier than the last frame's ({self.last_timestamp})")
        if height_m is not None and not np.isfinite(height_m):
            raise ValueError(f"{name}: height {height_m} is not a finite number of metres")
        reranker = reranker or self.reranker
        config, view = self.config, self.view
        elapsed = 0.0 if self.last_timestamp is None else timestamp - self.last_timestamp
        last_height = self.last_height_m
        storeys = None if height_m is None or last_height is None else (height_m - last_height) / config.floor_height_m
        first = not self.memory
        if storeys is not None and abs(storeys) >= 0.5:  # a ride: the belief moves with it, nothing else
            prior = climb(self.belief, view.names, storeys, config.height_error_m / config.floor_height_m)
            self.memory.clear()  # the texts and places seen on the floor left are not carried up
        else:  # the height says the camera stayed, or says nothing: then a long gap may have been a ride
            forget = config.floor_forget_after_s if storeys is None else 0.0
            prior = predict(self.belief, elapsed, config.floor_change_per_s, forget)
        query = reranker.query_texts(texts)
        posterior = view.posterior(retrieval, reranker.floor_evidence.votes(query), config, prior)

        indices = retrieval.indices
        recent = [m for m in self.memory if timestamp - m.timestamp <= config.text_memory_s]
        carried = [(0.5 ** ((timestamp - m.timestamp) / config.text_half_life_s), m.texts) for m in recent]
        floor_position = view.floor_positions(indices)
        belief = posterior if not first or config.first_frame_belief else prior  # a first frame as one frame
        bonus = config.belief_weight * belief[floor_position]
        votes = reranker.floor_bonus(query, indices)
        if votes is not None:
            bonus = bonus + votes
        if config.sequence_weight > 0 and recent:
            bonus = bonus + config.sequence_weight * self._place_consistency(indices, recent, timestamp)
        database_texts = [reranker.database_texts[i] for i in indices]
        reranked = rerank(query, database_texts, reranker.score, bonus, [(w, t) for w, t in carried if t])
        if config.alternatives == "frame":
            reranked = answer_first(reranked, rerank(query, database_texts, reranker.score, votes))

        support = []
        if len(reranked.order):
            top_texts = database_texts[reranked.order[0]]
            for memory in recent:
                shared = [t for t in memory.texts if reranker.score([t], top_texts)[0] > 0]
                if shared:
                    support.append(
                        {"frame": memory.name, "age_s": round(timestamp - memory.timestamp, 3), "texts": shared}
                    )
        weights = similarity_weights(retrieval.distances, config.vpr_temperature)
        telling = tuple(t for t in query if reranker.floor_evidence.tells_floor(t))  # not "0", "EXIT 2"
        self.memory.append(FrameMemory(name, timestamp, telling, indices.copy(), weights))
        self.belief, self.last_timestamp = posterior, timestamp
        self.last_height_m = height_m if height_m is not None else self.last_height_m  # the last one known
        self.unread = 0 if read else self.unread + 1
        self.last_read_timestamp = timestamp if read else self.last_read_timestamp
        return Fused(query, reranked, posterior, support)

    def _place_consistency(self, indices: np.ndarray, recent: Sequence[FrameMemory], timestamp: float) -> np.ndarray:
        """(K,) for each candidate, the age-weighted share of the recent frames' top-K similarity mass
        within ``sequence_radius_m`` of it on its floor: a stream that walked here saw this place's
        neighbourhood (a pose-based stand-in for SeqSLAM's matching along the mapping run's order)."""
        view, config = self.view, self.config
        xy, floors = view.image_xy[indices], view.image_floors[indices]
        total = np.zeros(len(indices))
        norm = 0.0
        for memory in recent:
            weight = 0.5 ** ((timestamp - memory.timestamp) / config.text_half_life_s)
            past_xy, past_floors = view.image_xy[memory.indices], view.image_floors[memory.indices]
            near = (floors[:, None] == past_floors[None, :]) & (
                np.hypot(*(xy[:, None, :] - past_xy[None, :, :]).transpose(2, 0, 1)) <= config.sequence_radius_m
            )
            total += weight * (near * memory.weights[None, :]).sum(axis=1)
            norm += weight
        return total / norm


class Stream:
    """A streaming localiser: push frames in order, get each frame's fused answer.

    Args:
        localizer: the map and its networks (shared by any number of streams).
        config: the fusion's settings; default: the localizer's.
    """

    def __init__(self, localizer: Localizer, config: StreamConfig | None = None):
        self.localizer = localizer
        config = config or localizer.stream_config
        with localizer.lock:  # the records the fusion's rows are of, for renumbering after a removal
            self._records = localizer.records
            self.fusion = StreamFusion(localizer.reranker, localizer.floor_view, config)
        self.last_read: CarriedView | None = None  # with read_carry: the last read frame's thumbnail and lines

    def reset(self) -> None:
        """Start over (a new stream, a lift ride the belief should not survive); cheap."""
        self.fusion.reset()
        self.last_read = None

    @property
    def nbytes(self) -> int:
        """Bytes held by this stream's state: the fusion's, and the last read frame's thumbnail and lines."""
        return self.fusion.nbytes + (self.last_read.nbytes if self.last_read is not None else 0)

    def push(
        self,
        frame: np.ndarray | str | Path | Extraction,
        timestamp: float | None = None,
        name: str | None = None,
        top: int | None = 10,
        exclude: Collection[int] = (),
        height_m: float | None = None,
    ) -> Localization | None:
        """Localise the next frame (an RGB uint8 (H, W, 3) array, an image file or an extraction).

        Args:
            timestamp: seconds; default one ``frame_interval_s`` after the last frame.
            height_m: the camera's height (metres, any fixed origin: a robot's odometry z, a barometer's
                altitude) where the robot knows it: a change of a storey or more moves the floor belief
                to the floor the ride reached (``StreamConfig.floor_height_m``).
            exclude: database indices this frame may not retrieve (evaluation protocols); what the
                map learned (floor evidence, idf, which texts are carried) is learned without them too.

        Returns:
            The fused answer, or None for a frame that cannot be used (unreadable, or older than the
            last): it is skipped with a warning and the stream goes on unchanged.
        """
        name = name or (str(frame) if isinstance(frame, str | Path) else "<frame>")
        timestamp = self.fusion.next_timestamp() if timestamp is None else float(timestamp)
        if self.fusion.last_timestamp is not None and timestamp < self.fusion.last_timestamp:
            warnings.warn(f"{name}: skipped, its timestamp {timestamp} is before the last frame's", stacklevel=2)
            return None
        if height_m is not None and not np.isfinite(height_m):
            warnings.warn(f"{name}: height {height_m} ignored (not a finite number of metres)", stacklevel=2)
            height_m = None
        config = self.fusion.config
        deferred = not isinstance(frame, Extraction) and (config.read_policy != "always" or config.read_carry)
        read, started = True, None
        known = None if config.read_carry else self.fusion.read_known(timestamp)
        if deferred and known is not None:  # decided without the retrieval: both branches side by side
            read, deferred = known, False
        if deferred and config.read_ahead == "decide" and not config.read_carry:
            read, deferred = self.fusion.wants_text(None, timestamp), False  # decided: both branches side by side
        try:
            image = None if isinstance(frame, Extraction) else _image(frame)
            coarse, width = self._coarse_side(image), config.read_line_width
            if deferred and self.fusion.starts_read(timestamp):
                started = self.localizer.extractor.start_read(image, coarse, width)  # beside the VPR branch
            extraction = (
                frame
                if image is None
                else self.localizer.extractor(image, read=read and not deferred, coarse_side=coarse, line_width=width)
            )
        except (ImageLoadError, ValueError) as error:
            if started is not None:  # a frame skipped: its read is not wanted either
                started.cancel()
            warnings.warn(f"{name}: skipped ({error}); the stream goes on", stacklevel=2)
            return None
        searched = None
        if deferred:  # the VPR branch first: its retrieval decides whether the frame is read
            searched = self._search(extraction.descriptor, exclude)
            read = self.fusion.wants_text(searched[1], timestamp)
            if read:
                extraction = self._read(image, extraction, coarse, started)
            elif started is not None:  # started beside the VPR branch, not wanted: given up
                started.cancel()
        with self.localizer.lock:  # one view of the map from the search to the answer, even while it grows
            if searched is None or searched[0] is not self.localizer.reranker:  # none yet, or the map changed
                searched = self._search(extraction.descriptor, exclude)
            _, retrieval, retrieval_s = searched
            retrieved = time.perf_counter()
            left_out = self.localizer.reranker.without(exclude) if exclude else None  # learned without them too
            fused = self.fusion.observe(name, timestamp, retrieval, extraction.texts, left_out, read, height_m)
            seconds = {"retrieval": retrieval_s, "fusion": time.perf_counter() - retrieved}
            return self.localizer.answer(
                name,
                extraction,
                retrieval,
                fused.query_texts,
                fused.reranked,
                fused.posterior,
                top,
                seconds,
                fused.support,
            )

    def _coarse_side(self, image: np.ndarray | None) -> int:
        """The side an (H, W, 3) frame is read coarse to fine from (0: in full, as a frame not given as an
        image is): :meth:`~textinplace.config.StreamConfig.coarse_side_for`."""
        if image is None:
            return 0
        side, first = self.localizer.extractor.model.det_side, not self.fusion.memory
        return self.fusion.config.coarse_side_for((image.shape[1], image.shape[0]), side, first)

    def _read(
        self, image: np.ndarray, extraction: Extraction, coarse_side: int, started: StartedRead | None = None
    ) -> Extraction:
        """``extraction`` with ``image``'s texts read (``started``: a read already under way, taken over),
        its lines from ``read_line_width``; with ``read_carry``, as :func:`read_carrying` reads."""
        config, extractor = self.fusion.config, self.localizer.extractor
        if not config.read_carry:
            return extractor.read(image, extraction, coarse_side, started=started, line_width=config.read_line_width)
        extraction, self.last_read = read_carrying(
            extractor, image, extraction, coarse_side, self.last_read, config.read_line_width
        )
        return extraction

    def _search(self, descriptor: np.ndarray, exclude: Collection[int]) -> tuple[Reranker, Retrieval, float]:
        """(the map's re-ranker at the search, the (K,) top-K of a (D,) descriptor, seconds), under the map's
        lock, the fusion following the map first if it changed (so the read gate and the fusion index the
        rows the search returns); a search kept while the map's re-ranker is the same one answers the frame."""
        with self.localizer.lock:
            if self.fusion.reranker is not self.localizer.reranker:
                renumbering = self.localizer.renumbering(self._records)
                self.fusion.follow(self.localizer.reranker, self.localizer.floor_view, renumbering)
                self._records = self.localizer.records
            start = time.perf_counter()
            reranker, retrieval = self.localizer.reranker, self.localizer.retrieve(descriptor, exclude)
            return reranker, retrieval, time.perf_counter() - start


def read_carrying(
    extractor: Extractor,
    image: np.ndarray,
    extraction: Extraction,
    coarse_side: int = 0,
    last_read: CarriedView | None = None,
    line_width: int = MIN_WIDTH,
) -> tuple[Extraction, CarriedView]:
    """Read ``image`` (RGB uint8 (H, W, 3); ``extraction`` made with ``read=False``) taking over the lines of
    ``last_read`` (a stream's last read frame) that it shows again, moved by optical flow
    (:func:`~textinplace.text.carry.follow`); when the whole view has not moved, nothing is read and the
    lines are the last frame's. Returns (the extraction with its texts, this frame as the last read one);
    the flow's seconds count in ``sts``."""
    start = time.perf_counter()
    gray, scale = thumbnail(image)
    carried, still = follow(last_read, gray) if last_read is not None else ([], False)
    if still:
        seconds = {**extraction.seconds, "sts": time.perf_counter() - start}
        extraction = Extraction(extraction.descriptor, line_words(carried), seconds, tuple(carried))
    else:
        followed = time.perf_counter() - start
        extraction = extractor.read(image, extraction, coarse_side, carried, line_width=line_width)
        extraction.seconds["sts"] += followed
    return extraction, CarriedView(gray, scale, extraction.lines)


def _image(frame: np.ndarray | str | Path) -> np.ndarray:
    """An RGB uint8 (H, W, 3) array from an array or a file.

    Raises:
        ImageLoadError: an unreadable file; ValueError: an array that is not (H, W, 3) uint8.
    """
    if isinstance(frame, np.ndarray):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 (H, W, 3) array, got {frame.dtype} {frame.shape}")
        return frame
    return load_image(frame)
