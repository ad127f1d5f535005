"""The Python API: extract, build a map, localise, evaluate. The CLI and the service call only this.

One image's way through the system::

    image -> load -> shared backbone M1 (once) -> VPR branch -> descriptor
                                               -> STS branch -> texts
          -> map: exact k-NN (faiss) -> top-K with their stored texts
          -> filter -> score -> re-ranked answer
"""

from __future__ import annotations

import copy
import threading
import time
import warnings
from collections.abc import Collection, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_all_start_methods, get_context
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from textinplace.backbones import Backbone, build_backbone
from textinplace.config import IndexConfig, ModelConfig, RerankConfig, StreamConfig, num_threads, num_workers
from textinplace.datasets.layout import Pose, list_images, parse_pose
from textinplace.fusion import floor_mass, observation_likelihood, place_agreement, similarity_weights, update
from textinplace.images import ImageLoadError, load_image
from textinplace.mapstore import MapError, MapRecord, MapStore, check_building_name, in_building
from textinplace.rerank import Reranked, answer_first, rerank
from textinplace.text.filters import IdfFilter, LLMFilter, TextFilter, compose, digit_filter
from textinplace.text.floors import FloorEvidence, bare_number
from textinplace.text.normalize import normalize_text
from textinplace.text.onnx_models import Cancel, cancellable
from textinplace.text.recognizer import MIN_WIDTH
from textinplace.text.scores import get_score
from textinplace.text.spotter import PPOCRDetector, ReadLine, TextBox, TextSpotter, line_words

FLUSH_EVERY = 32


@dataclass
class Extraction:
    """What the two branches make of one image: its descriptor (D,), its texts, seconds per stage, and the
    text lines those texts were read in (for carrying them into a stream's next frame; empty when unknown)."""

    descriptor: np.ndarray
    texts: list[TextBox]
    seconds: dict[str, float]
    lines: tuple[ReadLine, ...] = ()


@dataclass(frozen=True)
class StartedRead:
    """A text branch running in :class:`Extractor`'s side-by-side thread (:meth:`Extractor.start_read`)."""

    future: Future
    token: Cancel

    def result(self) -> tuple[list[ReadLine], float]:
        """The read's (lines, seconds), once it ends."""
        return self.future.result()

    def cancel(self) -> None:
        """Give the read up: not started, it never runs; running, its model call stops
        (:class:`~textinplace.text.onnx_models.Cancel`) and it ends with ``ReadCancelled``."""
        self.token.cancel()
        self.future.cancel()


class Extractor:
    """The local-parameter-sharing network: M1 once, then the VPR and text-spotting branches.

    ``side_by_side``: the text branch runs in a second thread while the VPR branch runs (from the image
    when the spotter has its own detector, from M1's output when it shares it), so a query takes about
    the slower branch's time instead of both; torch and onnxruntime release the GIL. Off in the worker
    processes of a parallel indexing, where the cores are already taken.
    """

    def __init__(self, model: ModelConfig | None = None, side_by_side: bool = True):
        self.model = model or ModelConfig()
        torch.set_num_threads(num_threads())
        detector = PPOCRDetector.for_model(self.model)
        self.backbone: Backbone = build_backbone(self.model, detector)
        self.spotter = TextSpotter.from_config(self.model, detector)
        # a thread per concurrent call (the service calls one Extractor from several threads)
        self._text_threads = ThreadPoolExecutor(thread_name_prefix="text-branch") if side_by_side else None

    @property
    def descriptor_dim(self) -> int:
        return self.backbone.descriptor_dim

    def __call__(
        self,
        image: np.ndarray,
        known: Extraction | None = None,
        read: bool = True,
        coarse_side: int = 0,
        line_width: int = MIN_WIDTH,
    ) -> Extraction:
        """RGB uint8 (H, W, 3) -> :class:`Extraction`; ``seconds`` has ``extraction`` (M1 + VPR branch) and
        ``sts`` (the text branch, which may have run beside it).

        ``known``: this image's extraction by a configuration with the same :meth:`ModelConfig.text_settings`;
        its texts and text-stage time are taken over and only the VPR branch runs. ``read`` False: only
        the VPR branch runs and no text is read (:meth:`read` reads it later). ``coarse_side``: read coarse
        to fine from a first pass at this side (0: as the model is set); ``line_width``: the narrowest
        recogniser input a text line is read at (``StreamConfig.read_line_width``; 320: rapidocr's).
        """
        if not read:
            known = Extraction(np.empty(0), [], {"sts": 0.0})
        start = time.perf_counter()
        beside = self._text_threads if known is None else None  # where the text branch runs, if not after
        own = not self.backbone.shares_text or coarse_side  # the text branch runs from the image
        reading = beside.submit(self._read, image, None, coarse_side, (), line_width) if beside and own else None
        shared = self.backbone.shared(image)
        if beside and not own:
            reading = beside.submit(self._read, image, shared, 0, (), line_width)
        descriptor = self.backbone.describe(shared)
        seconds = {"extraction": time.perf_counter() - start}
        if known is not None:
            return Extraction(descriptor, known.texts, {**seconds, "sts": known.seconds["sts"]})
        lines, seconds["sts"] = (
            reading.result() if reading is not None else self._read(image, shared, coarse_side, (), line_width)
        )
        return Extraction(descriptor, line_words(lines), seconds, tuple(lines))

    def start_read(self, image: np.ndarray, coarse_side: int = 0, line_width: int = MIN_WIDTH) -> StartedRead | None:
        """``image``'s text branch started in the side-by-side thread (None without one): :meth:`read`
        with ``started`` takes its result; a read nobody wants is given up with :meth:`StartedRead.cancel`
        (its model call stops, and its CPU with it)."""
        if self._text_threads is None:
            return None
        cancel = Cancel()
        reading = self._text_threads.submit(self._read_cancellable, cancel, image, coarse_side, line_width)
        return StartedRead(reading, cancel)

    def _read_cancellable(
        self, cancel: Cancel, image: np.ndarray, coarse_side: int, line_width: int
    ) -> tuple[list[ReadLine], float]:
        with cancellable(cancel):
            return self._read(image, None, coarse_side, (), line_width)

    def read(
        self,
        image: np.ndarray,
        extraction: Extraction,
        coarse_side: int = 0,
        carried: Sequence[ReadLine] = (),
        started: StartedRead | None = None,
        line_width: int = MIN_WIDTH,
    ) -> Extraction:
        """``extraction`` of ``image`` (made with ``read=False``) with the image's texts read; with
        ``coarse_side``, coarse to fine (a pass at that side finds the regions the detector's side reads);
        ``carried``: lines of an earlier frame moved into this one, taken over where detected again;
        ``started``: :meth:`start_read`'s read of ``image`` (at ``coarse_side`` and ``line_width``), whose
        result is taken; ``line_width``: as :meth:`__call__`'s."""
        if started is not None:
            lines, seconds = started.result()
        else:
            lines, seconds = self._read(image, None, coarse_side, carried, line_width)
        return Extraction(
            extraction.descriptor, line_words(lines), {**extraction.seconds, "sts": seconds}, tuple(lines)
        )

    def _read(
        self,
        image: np.ndarray,
        shared: list[torch.Tensor] | None,
        coarse_side: int = 0,
        carried: Sequence[ReadLine] = (),
        line_width: int = MIN_WIDTH,
    ) -> tuple[list[ReadLine], float]:
        """The text branch on ``image`` (from M1's ``shared`` maps when the detector shares them): lines, seconds."""
        start = time.perf_counter()
        probability = self.backbone.text_probability(shared) if shared is not None and not coarse_side else None
        stages = [s.numpy() for s in shared] if probability is not None else None  # the shared ppocr backbone
        lines = self.spotter.read_lines(image, probability, stages, coarse_side, carried, line_width)
        return lines, time.perf_counter() - start


@dataclass(frozen=True)
class ImageEntry:
    """An image to index: its file, its key in the map (the path relative to the folder), its pose."""

    path: Path
    key: str
    pose: Pose


def image_entries(folder: str | Path, building: str | None = None) -> list[ImageEntry]:
    """Every image under ``folder`` with its key and pose (of ``building``: None, the map's own), all
    names checked before any work starts.

    Raises:
        LayoutError: an empty folder, or a file name without coordinates.
        MapError: a ``building`` name a map cannot hold.
    """
    folder = Path(folder)
    if building is not None:
        check_building_name(building, f"{folder}: --building")
    return [
        ImageEntry(p, p.relative_to(folder).as_posix(), replace(parse_pose(p), building=building))
        for p in list_images(folder)
    ]


MIN_IMAGES_PER_WORKER = 32  # fewer images per process than this: starting one (~5 s) costs about what it saves
_worker_extractor: Extractor | None = None  # a worker process's own networks (see extract_entries)


def _start_worker(model: dict) -> None:
    global _worker_extractor
    _worker_extractor = Extractor(ModelConfig.from_dict(model), side_by_side=False)


def _extract_with(extractor: Extractor, path: Path, known: Extraction | None) -> Extraction | ImageLoadError:
    try:
        image = load_image(path)
    except ImageLoadError as error:
        return error
    return extractor(image, known)


def _extract_in_worker(path: Path, known: Extraction | None) -> Extraction | ImageLoadError:
    return _extract_with(_worker_extractor, path, known)


def extract_entries(
    extractor: Extractor,
    entries: Sequence[ImageEntry],
    known: Mapping[str, Extraction] | None = None,
    workers: int = 1,
) -> Iterator[tuple[ImageEntry, Extraction | ImageLoadError]]:
    """Each entry with its extraction (or the ImageLoadError of an unreadable file), in the entries' order.

    ``workers`` > 1: that many processes, each with its own networks of ``extractor.model`` (built once per
    process) and :func:`~textinplace.config.num_threads` threads, extract the images; the caller stays the
    only writer. ``known``: as in :func:`index_images`.
    """
    knowns = [known.get(e.key) if known else None for e in entries]
    if workers <= 1:
        for entry, entry_known in zip(entries, knowns):
            yield entry, _extract_with(extractor, entry.path, entry_known)
        return
    # fork where there is one (as torch's DataLoader): a spawned worker would re-run a user's script that
    # has no ``if __name__ == "__main__"`` guard; each worker builds its own networks either way
    context = get_context("fork" if "fork" in get_all_start_methods() else "spawn")
    pool = ProcessPoolExecutor(workers, context, initializer=_start_worker, initargs=(asdict(extractor.model),))
    try:
        yield from zip(entries, pool.map(_extract_in_worker, [e.path for e in entries], knowns))
    finally:  # an interrupted run drops the images not yet started instead of finishing them all
        pool.shutdown(wait=True, cancel_futures=True)


def index_images(
    store: MapStore,
    extractor: Extractor,
    entries: Sequence[ImageEntry],
    skip_bad: bool = False,
    progress: bool = True,
    desc: str = "indexing",
    known: Mapping[str, Extraction] | None = None,
    workers: int | None = None,
    replacing: Collection[str] = (),
) -> list[str]:
    """Add the entries not yet in ``store``; returns the files skipped as unreadable.

    Records are written in batches, so an interrupted run keeps what it finished and resumes there;
    with ``replacing`` (keys of the map), those images are removed and every entry added in one
    transaction once all are extracted (nothing changes before; an interrupted run leaves the old map).
    ``known`` (key -> extraction with the same text settings, e.g. :func:`known_extractions`) spares the
    text pass of those images. ``workers``: extraction processes (None: :func:`~textinplace.config.num_workers`,
    fewer when there would be under ``MIN_IMAGES_PER_WORKER`` images per process); the map is the same either way.

    Raises:
        ImageLoadError: an unreadable image (unless ``skip_bad``; the map keeps what was done).
        MapError: images without a building for a map of several buildings, an image whose key the map
            holds as another building's (before any extraction).
    """
    if any(e.pose.building is not None for e in entries):  # a key the map holds as another building's image
        held = {r.key: r.pose.building or store.building for r in store.records()}
        clash = [e.key for e in entries if e.key in held and held[e.key] != e.pose.building]
        if clash:
            raise MapError(
                f"{store.root}: {len(clash)} image(s) are in the map as another building's (e.g. {clash[0]}); "
                "nothing was changed: name the files apart, or map the run alone and `map merge` (it prefixes "
                "keys two buildings share)"
            )
    todo = [e for e in entries if e.key not in store or e.key in replacing]
    store.placed([MapRecord(e.key, "", e.pose, []) for e in todo], len(store) - len(replacing))  # before any work
    if workers is None:
        workers = max(1, min(num_workers(), len(todo) // MIN_IMAGES_PER_WORKER))
    skipped: list[str] = []
    records: list[MapRecord] = []
    descriptors: list[np.ndarray] = []
    bar = tqdm(total=len(todo), desc=desc, unit="img", disable=not progress or not todo)
    try:
        for entry, extraction in extract_entries(extractor, todo, known, workers):
            bar.update()
            if isinstance(extraction, ImageLoadError):
                if not skip_bad:
                    raise extraction
                warnings.warn(str(extraction), stacklevel=2)
                skipped.append(str(entry.path))
                continue
            records.append(
                MapRecord(entry.key, str(entry.path.resolve()), entry.pose, extraction.texts, extraction.seconds)
            )
            descriptors.append(extraction.descriptor)
            if len(records) >= FLUSH_EVERY and not replacing:
                store.add(records, np.stack(descriptors))
                records, descriptors = [], []
    finally:
        bar.close()
        if records and not replacing:
            store.add(records, np.stack(descriptors))
    if replacing:
        store.change(replacing, records, np.array(descriptors, np.float32).reshape(len(records), -1))
    return skipped


def known_extractions(maps: Iterable[Path], model: ModelConfig) -> dict[str, Extraction]:
    """Key -> texts and text-stage time already stored in those of ``maps`` (folders) that read text as
    ``model`` does (same :meth:`ModelConfig.text_settings`), so a map with another VPR head needs no text
    pass. Folders that hold no readable map are passed over."""
    known: dict[str, Extraction] = {}
    fingerprint, settings = model.fingerprint(), model.text_settings()  # the fingerprint hashes the checkpoint
    for folder in maps:
        try:
            store = MapStore.open(folder)
        except MapError:
            continue
        if store.fingerprint != fingerprint and store.model.text_settings() == settings:
            known.update(
                (r.key, Extraction(np.empty(0), r.texts, r.seconds)) for r in store.records() if "sts" in r.seconds
            )
        store.close()
    return known


def build_map(
    images_dir: str | Path,
    map_dir: str | Path,
    model: ModelConfig | None = None,
    skip_bad: bool = False,
    progress: bool = True,
    index: IndexConfig | None = None,
    building: str | None = None,
) -> MapStore:
    """Index every image under ``images_dir`` (named ``@x@y@floor@heading@name@.jpg``) into ``map_dir``.

    Images already in the map are skipped; a map of another configuration, or of another ``index`` than
    one asked for, is refused (MapError). ``index`` None: the map's own, ``flat`` for a new map.
    ``building``: the building these images are of (another than the map's makes a map of several).
    """
    entries = image_entries(images_dir, building)  # the names checked before the map is made
    extractor = Extractor(model)
    store = MapStore.create(map_dir, extractor.model, extractor.descriptor_dim, index)
    store.first_building(building)
    index_images(store, extractor, entries, skip_bad=skip_bad, progress=progress)
    return store


def convert_map(map_dir: str | Path, index: IndexConfig) -> MapStore:
    """Rebuild the index of the map at ``map_dir`` as ``index`` from its stored descriptors (no extraction)."""
    store = MapStore.open(map_dir)
    store.convert(index)
    return store


@dataclass
class Candidate:
    """One retrieved database image."""

    rank: int
    vpr_rank: int
    key: str
    path: str
    pose: Pose
    distance: float
    text_score: float
    matched_texts: list[str]
    texts: list[str]

    def to_dict(self) -> dict:
        return {
            "rank": self.rank,
            "vpr_rank": self.vpr_rank,
            "image": self.key,
            "path": self.path,
            "x": self.pose.x,
            "y": self.pose.y,
            **({} if self.pose.building is None else {"building": self.pose.building}),
            "floor": self.pose.floor,
            "heading": self.pose.heading,
            "distance": round(self.distance, 6),
            "text_score": round(self.text_score, 4),
            "matched_texts": self.matched_texts,
            "texts": self.texts,
        }


@dataclass
class Localization:
    """The answer for one query: candidates best first, the query's texts, seconds per stage.

    Attributes:
        query_texts: the query's normalised, filtered texts that took part in re-ranking.
        text_boxes: every text read in the query frame, with its quadrilateral and confidence.
        floor: the answered floor (the top candidate's), None when nothing was retrieved.
        building: the answered building in a map of several (the top candidate's), else None.
        confidence: in [0, 1], the belief in the answered floor times the share of the similar images on
            that floor that agree with the top answer's place (:mod:`textinplace.fusion`).
        floor_posterior: floor -> probability, from this frame alone or, in a stream, fused over frames;
            in a map of several buildings keyed ``"BUILDING/FLOOR"`` (:func:`floor_label`).
        support: for a stream, the earlier frames whose texts supported the answer (name, age, texts).
    """

    query: str
    query_texts: list[str]
    candidates: list[Candidate]
    seconds: dict[str, float] = field(default_factory=dict)
    text_boxes: list[TextBox] = field(default_factory=list)
    floor: int | None = None
    confidence: float = 0.0
    floor_posterior: dict[int | str, float] = field(default_factory=dict)
    support: list[dict] = field(default_factory=list)
    building: str | None = None

    @property
    def floor_belief(self) -> float:
        """The posterior of the answered floor (0 without an answer)."""
        if self.floor is None:
            return 0.0
        return self.floor_posterior.get(
            floor_label((self.building, self.floor)), self.floor_posterior.get(self.floor, 0.0)
        )

    def to_dict(self) -> dict:
        return {
            "query": self.query,
            **({} if self.building is None else {"building": self.building}),
            "floor": self.floor,
            "confidence": round(self.confidence, 4),
            "floor_posterior": {str(f): round(p, 4) for f, p in self.floor_posterior.items()},
            "query_texts": self.query_texts,
            "text_boxes": [t.to_dict() for t in self.text_boxes],
            "support": self.support,
            "seconds": {k: round(v, 5) for k, v in self.seconds.items()},
            "candidates": [c.to_dict() for c in self.candidates],
        }


def place_key(pose: Pose, cell_m: float = 10.0) -> tuple[int, int, int]:
    """A coarse place: the floor and a ``cell_m`` grid cell."""
    return pose.floor, int(np.floor(pose.x / cell_m)), int(np.floor(pose.y / cell_m))


FloorName = tuple[str | None, int]  # (building, floor number): a floor as answers name it


def floor_ids(poses: Sequence[Pose]) -> tuple[np.ndarray, dict[int, FloorName]]:
    """(N,) an opaque floor id per pose, and id -> (building, floor) of each id.

    A map of one building (every pose of one building, or of none) numbers its floors by themselves:
    the id is the floor, as maps always did. A map of several numbers its (building, floor) pairs 0, 1, ...
    in order, so floor 3 of building A and floor 3 of building B are two floors for the floor evidence,
    the idf filter, the floor belief and a stream's fusion.
    """
    buildings = {p.building for p in poses}
    if len(buildings) <= 1:
        building = next(iter(buildings), None)
        ids = np.array([p.floor for p in poses], dtype=np.int64)
        return ids, {int(f): (building, int(f)) for f in set(ids.tolist())}
    names = sorted({(p.building or "", p.floor) for p in poses})
    number = {name: i for i, name in enumerate(names)}
    ids = np.array([number[(p.building or "", p.floor)] for p in poses], dtype=np.int64)
    return ids, {i: (b or None, f) for i, (b, f) in enumerate(names)}


def floor_label(name: FloorName) -> int | str:
    """How an answer names a floor: its number in a map of one building, ``"BUILDING/FLOOR"`` in one of several."""
    building, floor = name
    return floor if building is None else f"{building}/{floor}"


def normalised_texts(texts: Iterable[TextBox], config: RerankConfig) -> list[str]:
    """The normalised strings of the texts read with at least ``config.min_text_score`` confidence (a bare
    number: ``config.bare_number_min_score``): what re-ranking matches, before its filters."""
    kept = []
    for box in texts:
        if box.score < config.min_text_score or not (text := normalize_text(box.text, config.fix_confusions)):
            continue
        if box.score < config.bare_number_min_score and bare_number(text):
            continue
        kept.append(text)
    return kept


class Reranker:
    """Filters and the score of a :class:`RerankConfig`, with the map's texts normalised once.

    The query side goes through every filter; the database side through the cheap ones (``llm``
    is asked about queries only, as in the authors' code; its answers still pass the digit rule).
    """

    def __init__(self, config: RerankConfig, records: Sequence[MapRecord], cache_dir: Path | None = None):
        self.config = config
        self.score = get_score(config.score, config.fuzzy_min_ratio)
        self.normalised = [self.normalise(r.texts) for r in records]
        ids, names = floor_ids([r.pose for r in records])  # floors per building in a map of several
        several = len({building for building, _ in names.values()}) > 1
        places = [(int(i), *place_key(r.pose)[1:]) for i, r in zip(ids, records)]
        self.idf: IdfFilter | None = None
        self.query_filters: list[TextFilter] = []
        self.database_filters: list[TextFilter] = []
        for name in config.filters:
            if name == "digits":
                self.query_filters.append(digit_filter)
                self.database_filters.append(digit_filter)
            elif name == "idf":
                self.idf = IdfFilter(
                    ((place[0], place, t) for place, t in zip(places, self.normalised)),
                    config.idf_min_purity,
                    config.idf_max_places,
                )
                self.query_filters.append(self.idf)
                self.database_filters.append(self.idf)
            elif name == "llm":
                cache = cache_dir / "llm_cache.json" if cache_dir else None
                self.query_filters.append(LLMFilter(config.llm, cache))
                self.database_filters.append(digit_filter)
            else:
                raise ValueError(f"unknown filter '{name}'; choose digits, idf or llm")
        self.query_filter = compose(self.query_filters)
        self.database_texts = [compose(self.database_filters)(t) for t in self.normalised]
        self.floors = ids
        self.floor_evidence = FloorEvidence(
            ((place[0], place, t) for place, t in zip(places, self.database_texts)),
            numbering=config.floor_numbering,
            signs=config.floor_signs,
            mirrored=config.floor_signs_mirrored,
            levels=names if several else None,
        )

    def without(self, rows: Collection[int]) -> Reranker:
        """This re-ranker as if database images ``rows`` were not in the map: the idf filter and the
        floor evidence learned without them, the other images' texts through the filters so learned.

        For evaluation protocols: a query that may not retrieve ``rows`` (its own video's neighbours,
        its stream's frames) then uses nothing learned from them either. Costs what those rows hold,
        not a rebuild; this re-ranker (the live map's) is left as it is.
        """
        rows = set(rows)
        if not rows:
            return self
        reranker = copy.copy(self)
        replaced: dict[int, list[str]] = {}
        if self.idf is not None and (idf := self.idf.without(rows)) is not self.idf:
            reranker.query_filters = [idf if f is self.idf else f for f in self.query_filters]
            reranker.database_filters = [idf if f is self.idf else f for f in self.database_filters]
            reranker.idf, reranker.query_filter = idf, compose(reranker.query_filters)
            flipped = idf.dropped ^ self.idf.dropped
            affected = {r for t in flipped for r in self.idf.counts.rows_of.get(t, ())} - rows
            if affected:
                database_filter = compose(reranker.database_filters)
                replaced = {r: database_filter(self.normalised[r]) for r in sorted(affected)}
                reranker.database_texts = list(self.database_texts)
                for r, texts in replaced.items():
                    reranker.database_texts[r] = texts
        reranker.floor_evidence = self.floor_evidence.without(rows, replaced)
        return reranker

    def normalise(self, texts: Iterable[TextBox]) -> list[str]:
        """The normalised strings of the texts read surely enough (:func:`normalised_texts`)."""
        return normalised_texts(texts, self.config)

    def query_texts(self, texts: Iterable[TextBox]) -> list[str]:
        """The query-side texts that take part in re-ranking: normalised, then through every filter."""
        return self.query_filter(self.normalise(texts))

    def floor_bonus(self, query: Sequence[str], candidates: Sequence[int]) -> np.ndarray | None:
        """(K,) ``floor_weight`` times the floor votes of the (filtered) ``query`` texts for each candidate."""
        if self.config.floor_weight <= 0:
            return None
        votes = self.floor_evidence.votes(query)
        return self.config.floor_weight * np.array([votes.get(f, 0.0) for f in self.floors[candidates]])

    def __call__(self, query_texts: Sequence[TextBox], candidates: Sequence[int]):
        """(filtered query texts, :class:`~textinplace.rerank.Reranked`) for database indices ``candidates``."""
        query = self.query_texts(query_texts)
        bonus = self.floor_bonus(query, candidates)
        return query, rerank(query, [self.database_texts[i] for i in candidates], self.score, bonus)


@dataclass(frozen=True)
class Retrieval:
    """One frame's VPR top-K: (K,) database indices best first and their (K,) squared L2 distances."""

    indices: np.ndarray
    distances: np.ndarray


@dataclass(frozen=True)
class FloorView:
    """What the floor belief needs of a map: its floors (F,), each image's floor (N,) and (x, y) (N, 2).

    A floor is an opaque id (:func:`floor_ids`: the floor number in a map of one building, one id per
    (building, floor) in a map of several); ``names`` (F,) is each one's (building, floor)."""

    floors: tuple[int, ...]
    image_floors: np.ndarray
    image_xy: np.ndarray
    names: tuple[FloorName, ...] = ()

    @classmethod
    def of(cls, poses: Sequence[Pose]) -> FloorView:
        image_floors, names = floor_ids(poses)
        xy = np.array([(p.x, p.y) for p in poses], dtype=np.float64).reshape(-1, 2)
        floors = tuple(sorted(names))
        return cls(floors, image_floors, xy, tuple(names[f] for f in floors))

    def labels(self) -> list[int | str]:
        """How answers name :attr:`floors` (:func:`floor_label`)."""
        several = len({building for building, _ in self.names}) > 1
        return [floor_label(name) for name in self.names] if several else list(self.floors)

    def posterior(
        self,
        retrieval: Retrieval,
        votes: Mapping[int, float],
        config: StreamConfig,
        prior: np.ndarray | None = None,
    ) -> np.ndarray:
        """(F,) the floor belief after one frame: ``prior`` (F,; None = uniform) times the frame's
        likelihood of each floor from its VPR top-K and its texts' floor ``votes``."""
        weights = similarity_weights(retrieval.distances, config.vpr_temperature)
        mass = floor_mass(self.image_floors[retrieval.indices], weights, self.floors)
        likelihood = observation_likelihood(mass, votes, self.floors, config.vpr_floor_floor, config.text_strength)
        return update(np.full(len(self.floors), 1.0 / len(self.floors)) if prior is None else prior, likelihood)

    def floor_positions(self, indices: np.ndarray) -> np.ndarray:
        """(K,) the position in :attr:`floors` of each of the (K,) database images' floors."""
        return np.searchsorted(np.array(self.floors), self.image_floors[indices])

    def confidence(self, retrieval: Retrieval, top: int, posterior: np.ndarray, config: StreamConfig) -> float:
        """Belief in the floor of database image ``top`` times the place agreement of the top-K there."""
        weights = similarity_weights(retrieval.distances, config.vpr_temperature)
        position = int(np.flatnonzero(retrieval.indices == top)[0])
        agreement = place_agreement(
            self.image_xy[retrieval.indices],
            self.image_floors[retrieval.indices],
            weights,
            position,
            config.place_radius_m,
        )
        return float(posterior[self.floors.index(int(self.image_floors[top]))]) * agreement


def rank_one_frame(
    reranker: Reranker, view: FloorView, retrieval: Retrieval, texts: Sequence[TextBox], config: StreamConfig
) -> tuple[list[str], Reranked, np.ndarray]:
    """One frame alone: (its filtered texts, its re-ranked top-K, its (F,) floor posterior).

    Re-ranked by text (and the floor votes of its texts); with ``config.first_frame_belief`` the answer
    is the candidate whose score plus ``belief_weight`` times the frame's own posterior in its floor is
    highest (its top-K's similarity mass per floor: a floor-level vote), and the list goes on in the text
    order, as a stream's first frame is answered (:class:`~textinplace.stream.StreamFusion`).
    """
    query, ranked = reranker(texts, retrieval.indices)
    posterior = view.posterior(retrieval, reranker.floor_evidence.votes(query), config)
    if config.first_frame_belief and len(retrieval.indices):
        belief = config.belief_weight * posterior[view.floor_positions(retrieval.indices)]
        votes = reranker.floor_bonus(query, retrieval.indices)
        database_texts = [reranker.database_texts[i] for i in retrieval.indices]
        fused = rerank(query, database_texts, reranker.score, belief if votes is None else belief + votes)
        ranked = answer_first(fused, ranked)
    return query, ranked, posterior


class Localizer:
    """Answer "where am I?" against a map, with the map's own model configuration.

    Args:
        map_dir: a map built by :func:`build_map`.
        rerank: filters, score and K (the map does not depend on them).
        stream: how the floor belief and the confidence weigh the evidence (also for one frame).

    The map may change while it answers (:meth:`add_extraction`, :meth:`change`): readers see it through
    one :class:`MapView` at a time, and ``lock`` keeps a search, its re-ranking and its answer on one view.
    ``extractor``: networks of the map's model to share (several maps served by one process).
    """

    def __init__(
        self,
        map_dir: str | Path,
        rerank: RerankConfig | None = None,
        stream: StreamConfig | None = None,
        extractor: Extractor | None = None,
    ):
        self.store = MapStore.open(map_dir)
        if extractor is not None and extractor.model != self.store.model:
            raise MapError(f"{map_dir}: built with {self.store.model}, the networks given are of {extractor.model}")
        self.extractor = extractor or Extractor(self.store.model)
        self.config = rerank or RerankConfig()
        self.stream_config = stream or StreamConfig()
        self.lock = threading.RLock()  # from a search to its answer; an add's index write waits for it
        self._view = MapView.of(self.store.records(), self.config, Path(map_dir))

    @property
    def records(self) -> list[MapRecord]:
        return self._view.records

    @property
    def reranker(self) -> Reranker:
        return self._view.reranker(self.config)

    @property
    def floor_view(self) -> FloorView:
        return self._view.floor_view

    def record(self, key: str) -> MapRecord | None:
        """The map's record of ``key``, or None."""
        position = self._view.positions.get(key)
        return None if position is None else self._view.records[position]

    def retrieve(self, descriptor: np.ndarray, exclude: Collection[int] = (), k: int | None = None) -> Retrieval:
        """The top-``k`` (default: the re-ranking's K) of a (D,) descriptor, leaving out the database
        indices in ``exclude``."""
        k = k or self.config.top_k
        with self.lock:  # a faiss index must not grow while it is searched
            indices, distances = self.store.search(descriptor[None], k + len(exclude))
        keep = [i for i, index in enumerate(indices[0]) if index >= 0 and int(index) not in exclude][:k]
        return Retrieval(indices[0][keep], distances[0][keep])

    def answer(
        self,
        name: str,
        extraction: Extraction,
        retrieval: Retrieval,
        query_texts: list[str],
        reranked: Reranked,
        posterior: np.ndarray,
        top: int | None,
        seconds: Mapping[str, float],
        support: list[dict] | None = None,
        reranker: Reranker | None = None,
    ) -> Localization:
        """The :class:`Localization` of a re-ranked retrieval (by ``reranker``, default the Localizer's)
        with its floor ``posterior`` (F,)."""
        reranker = reranker or self.reranker
        candidates = []
        for rank, (position, score, matched) in enumerate(zip(reranked.order, reranked.scores, reranked.matched)):
            if top is not None and rank >= top:
                break
            index = int(retrieval.indices[position])
            record = self.records[index]
            candidates.append(
                Candidate(
                    rank,
                    int(position),
                    record.key,
                    record.path,
                    record.pose,
                    float(retrieval.distances[position]),
                    float(score),
                    matched,
                    reranker.database_texts[index],
                )
            )
        best = int(retrieval.indices[reranked.order[0]]) if len(reranked.order) else None
        return Localization(
            name,
            query_texts,
            candidates,
            dict(extraction.seconds, **seconds),
            list(extraction.texts),
            None if best is None else self.records[best].pose.floor,
            0.0 if best is None else self.floor_view.confidence(retrieval, best, posterior, self.stream_config),
            {f: float(p) for f, p in zip(self.floor_view.labels(), posterior)},
            support or [],
            None if best is None else self.records[best].pose.building,
        )

    def localize_extraction(
        self, name: str, extraction: Extraction, top: int | None = None, rerank: RerankConfig | None = None
    ) -> Localization:
        """Retrieve and re-rank for an already extracted query (by ``rerank`` instead of the Localizer's
        own configuration); the floor posterior is this frame's alone."""
        with self.lock:
            reranker = self._view.reranker(rerank or self.config)
            start = time.perf_counter()
            retrieval = self.retrieve(extraction.descriptor, k=reranker.config.top_k)
            retrieved = time.perf_counter()
            query_texts, reranked, posterior = rank_one_frame(
                reranker, self.floor_view, retrieval, extraction.texts, self.stream_config
            )
            seconds = {"retrieval": retrieved - start, "rerank": time.perf_counter() - retrieved}
            return self.answer(
                name, extraction, retrieval, query_texts, reranked, posterior, top, seconds, reranker=reranker
            )

    def localize(self, image: str | Path | np.ndarray, top: int | None = 10) -> Localization:
        """Localise one photo (a path or an RGB uint8 array)."""
        name = "<array>" if isinstance(image, np.ndarray) else str(image)
        array = image if isinstance(image, np.ndarray) else load_image(image)
        return self.localize_extraction(name, self.extractor(array), top)

    def add_extraction(
        self, key: str, path: str, pose: Pose, extraction: Extraction, command: str | None = None
    ) -> MapRecord:
        """Add one extracted image to the map durably, then show it to readers: a search sees the map
        before the add or after it, never half of it. One writer: call from the thread that made the
        Localizer (the map's SQLite connection belongs to it).

        Raises:
            MapError: ``key`` is already in the map.
        """
        if key in self.store:
            raise MapError(f"{key}: already in the map; add it under another name")
        record = MapRecord(key, path, pose, extraction.texts, extraction.seconds)
        self.change((), [record], extraction.descriptor[None], command)
        return record

    def change(
        self,
        remove: Collection[str],
        records: Sequence[MapRecord],
        descriptors: np.ndarray,
        command: str | None = None,
    ) -> None:
        """Remove the images ``remove`` and add ``records`` with their (N, D) ``descriptors`` durably, as
        one step (:meth:`MapStore.change`), then show readers the new map: its view, and the map-learned
        statistics (idf, floor evidence), are made again from the records it holds. One writer, as
        :meth:`add_extraction`.

        Raises:
            MapError: a key to remove that is not in the map, or a key to add that is; nothing changes.
        """
        gone = set(remove)
        self.store.check_change(gone, [r.key for r in records])
        placed, named = self.store.placed(records, len(self.store) - len(gone))  # as the map will hold them
        kept = [r for r in self._view.records if r.key not in gone]
        if named and not self.store.names_per_image:  # a map of several buildings now: its images get its name
            kept = [in_building(r, self.store.building) for r in kept]
        view = MapView.of([*kept, *placed], self.config, self._view.cache_dir)  # readers keep the old one

        def show() -> None:
            self._view = view

        # under the lock: the index growing, the commit and the new view; a compaction this makes due is
        # built while searches go on, and takes the lock only to switch over
        self.store.change(gone, records, descriptors, command, guard=self.lock, committed=show)

    def compact(self, command: str | None = None) -> None:
        """Drop the removed images' descriptors from the index: the next generation is built while searches
        go on over the current one (they wait only for the switch). One writer, as :meth:`add_extraction`."""
        self.store.compact(command, guard=self.lock)

    def renumbering(self, records: Sequence[MapRecord]) -> np.ndarray | None:
        """(N,) for each row of an earlier view's ``records``, its row in the map now (-1: removed since);
        None when the map only grew (every row kept its number)."""
        now = self._view.records
        if len(records) <= len(now) and all(a is b for a, b in zip(records, now)):
            return None
        return np.array([self._view.positions.get(r.key, -1) for r in records], dtype=np.int64)

    def add_image(self, image: np.ndarray, key: str, pose: Pose, path: str) -> MapRecord:
        """Extract an RGB uint8 (H, W, 3) image stored at ``path`` and add it as ``key`` (:meth:`add_extraction`)."""
        return self.add_extraction(key, path, pose, self.extractor(image))


@dataclass(frozen=True)
class MapView:
    """What the readers of a changing map see at once: its records, their positions by key, its floors,
    and the re-rankers over them (one per re-ranking configuration asked for). Replaced whole by each change."""

    records: list[MapRecord]
    positions: dict[str, int]
    floor_view: FloorView
    cache_dir: Path
    rerankers: dict[RerankConfig, Reranker] = field(default_factory=dict)

    MAX_RERANKERS = 8

    @classmethod
    def of(cls, records: list[MapRecord], config: RerankConfig, cache_dir: Path) -> MapView:
        positions = {r.key: i for i, r in enumerate(records)}
        view = cls(records, positions, FloorView.of([r.pose for r in records]), cache_dir)
        view.reranker(config)  # made before readers see the view
        return view

    def reranker(self, config: RerankConfig) -> Reranker:
        """The re-ranker of ``config`` over these records (kept for the first few configurations)."""
        reranker = self.rerankers.get(config)
        if reranker is None:
            reranker = Reranker(config, self.records, self.cache_dir)
            if len(self.rerankers) < self.MAX_RERANKERS:
                self.rerankers[config] = reranker
        return reranker
