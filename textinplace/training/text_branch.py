"""Training the text branch's adapter and bridge with the detector and recogniser frozen (CTC loss, CPU).

What is frozen is computed once and cached per word: the recogniser's sequence features (T, 120) and,
for the bridge, the rectified crop of the detector-backbone features (144, 4, T). Two sources of words:

* word crops with transcriptions (``gt.txt`` lines ``word_N.png, "text"``, ICDAR 2015 word-train). The
  scene images are not there, so the detector sees each crop alone on a canvas scaled like the scene
  (``scene_scale``, with a replicated margin): the bridge learns from real text without the context;
* scenes with ICDAR-format boxes (``images`` + ``gt`` files, e.g. the synthetic building's views and
  ``gts/``): the detector runs on the whole image, the crops are cut with the ground-truth quads.

Training then only runs the small modules and the frozen 120 -> 18,710 CTC head.
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from textinplace.evaluation.spotting import DONT_CARE, read_icdar_gt
from textinplace.text.bridge import BranchInput, TextBranch, bridge_crops, reading_quads, stage_maps, step_columns
from textinplace.text.recognizer import encode, frozen_features, greedy_decode, head_logits, prepare

log = logging.getLogger(__name__)
MARGIN = 16  # canvas pixels around a lone word crop


@dataclass
class WordSample:
    """One cached word: recogniser features (T, 120), its resized width, target classes, the text, and
    the bridge crop (144, 4, T) float16 when the detector features are known."""

    features: np.ndarray
    width: int
    target: list[int] | None
    text: str
    crop: np.ndarray | None = None


def read_word_list(root: str | Path) -> list[tuple[Path, str]]:
    """``root/gt.txt`` -> [(crop path, transcription)], in file order (UTF-8, optional BOM)."""
    root = Path(root)
    pattern = re.compile(r'^(?P<name>[^,]+),\s*"(?P<text>.*)"\s*$')
    items = []
    for number, line in enumerate((root / "gt.txt").read_text(encoding="utf-8-sig").splitlines(), start=1):
        if not line.strip():
            continue
        match = pattern.match(line)
        if not match:
            raise ValueError(f"{root / 'gt.txt'} line {number}: expected 'word_N.png, \"text\"'")
        items.append((root / match["name"], match["text"]))
    return items


def holdout_split(count: int, share: float = 0.12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fixed random split of ``range(count)``: (training indices, held-apart indices), both sorted."""
    if not 0 < share < 1:
        raise ValueError(f"held-apart share {share}: expected 0 < share < 1")
    order = np.random.default_rng(seed).permutation(count)
    held = int(round(share * count))
    return np.sort(order[held:]), np.sort(order[:held])


def _network_input(bgr: np.ndarray) -> np.ndarray:
    """BGR uint8 (H, W, 3), sides multiples of 32 -> the detector input (1, 3, H, W)."""
    return np.ascontiguousarray(((bgr.astype(np.float32) / 255.0 - 0.5) / 0.5).transpose(2, 0, 1)[None])


def _word_sample(crop_bgr: np.ndarray, text: str, maps=None, reading: np.ndarray | None = None) -> WordSample:
    batch, widths = prepare([crop_bgr])
    features = frozen_features(batch)[0]
    crop = None
    if maps is not None:
        crop = bridge_crops(maps, reading[None], widths, features.shape[0])[0].numpy().astype(np.float16)
    return WordSample(features, widths[0], encode(text), text, crop)


def read_crop(path: str | Path) -> np.ndarray:
    """A word crop file as BGR uint8 (H, W, 3); ValueError naming the file when it cannot be read."""
    crop = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if crop is None:
        raise ValueError(f"{path}: unreadable word crop")
    return crop


def word_pairs(items: Sequence[tuple[Path, str]], count: int, seed: int = 0) -> list[tuple[np.ndarray, str]]:
    """``count`` two-word lines made of random crops side by side: (BGR image, "first second").

    The detector hands the recogniser whole lines, which single-word crops never show: without such
    lines a trained branch forgets the space and the spotter stops splitting lines into words. Both
    crops are brought to the taller one's height, with a gap of 0.4 x that height in their edge colour.
    """
    rng = np.random.default_rng(seed)
    lines = []
    for _ in range(count):
        (path_a, text_a), (path_b, text_b) = (items[int(i)] for i in rng.choice(len(items), 2, replace=False))
        a, b = read_crop(path_a), read_crop(path_b)
        height = max(a.shape[0], b.shape[0])
        a, b = (cv2.resize(c, (max(1, round(c.shape[1] * height / c.shape[0])), height)) for c in (a, b))
        edge = np.concatenate([a[:, -1], b[:, 0]]).mean(0)
        gap = np.broadcast_to(edge.astype(np.uint8), (height, max(2, round(0.4 * height)), 3))
        lines.append((np.ascontiguousarray(np.concatenate([a, gap, b], 1)), f"{text_a} {text_b}"))
    return lines


def lone_word_samples(
    items: Sequence[tuple[Path | np.ndarray, str]], detector=None, scene_scale: float = 0.75
) -> list[WordSample]:
    """Cache word crops (files or BGR arrays); with ``detector`` (a PPOCRDetector) also the bridge crop
    of each word shown alone.

    The crop is scaled by ``scene_scale`` (ICDAR's 1280-px scenes seen at a 960-px detector side),
    given a replicated margin and padded to multiples of 32, then run through the detector backbone.
    """
    samples = []
    for source, text in items:
        crop = source if isinstance(source, np.ndarray) else read_crop(source)
        maps = reading = None
        if detector is not None:
            h, w = crop.shape[:2]
            sw, sh = max(1, round(w * scene_scale)), max(1, round(h * scene_scale))
            small = cv2.resize(crop, (sw, sh), interpolation=cv2.INTER_AREA)
            width = math.ceil((sw + 2 * MARGIN) / 32) * 32
            height = math.ceil((sh + 2 * MARGIN) / 32) * 32
            canvas = cv2.copyMakeBorder(
                small, MARGIN, height - sh - MARGIN, MARGIN, width - sw - MARGIN, cv2.BORDER_REPLICATE
            )
            maps = stage_maps(detector.backbone(_network_input(canvas)))
            quad = np.array([[[0, 0], [sw, 0], [sw, sh], [0, sh]]], np.float64) + MARGIN
            reading = reading_quads(quad, (width, height), (width, height))[0]
        samples.append(_word_sample(crop, text, maps, reading))
    return samples


def scene_samples(pairs: Iterable[tuple[Path, Path]], detector, min_height_px: float = 6.0) -> list[WordSample]:
    """Cache the ground-truth words of scenes: [(image path, ICDAR gt path)] -> samples with bridge crops.

    Don't-care boxes and boxes lower than ``min_height_px`` are skipped.
    """
    from textinplace.images import load_image
    from textinplace.text.spotter import crop_quad

    samples = []
    for image_path, gt_path in pairs:
        boxes = [b for b in read_icdar_gt(gt_path) if b.text != DONT_CARE and b.text.strip()]
        boxes = [b for b in boxes if _quad_height(b.quad) >= min_height_px]
        if not boxes:
            continue
        image = load_image(image_path)
        network_input = detector.prepare(image)
        maps = stage_maps(detector.backbone(network_input))
        size = (image.shape[1], image.shape[0])
        quads = np.stack([b.quad for b in boxes]).astype(np.float32)
        reading = reading_quads(quads, (network_input.shape[3], network_input.shape[2]), size)
        bgr = np.ascontiguousarray(image[:, :, ::-1])
        for box, quad, corners in zip(boxes, quads, reading):
            samples.append(_word_sample(crop_quad(bgr, quad), box.text, maps, corners))
    return samples


def _quad_height(quad: np.ndarray) -> float:
    return float(min(np.linalg.norm(quad[0] - quad[3]), np.linalg.norm(quad[1] - quad[2])))


def collate(samples: Sequence[WordSample], with_crops: bool) -> tuple[BranchInput, list[int]]:
    """Pad a batch to its longest sequence: (BranchInput, each sample's number of steps)."""
    steps = [s.features.shape[0] for s in samples]
    longest = max(steps)
    features = torch.zeros(len(samples), longest, samples[0].features.shape[1])
    for row, s in enumerate(samples):
        features[row, : steps[row]] = torch.from_numpy(s.features)
    _, valid = step_columns([s.width for s in samples], longest)
    crop = None
    if with_crops:
        if any(s.crop is None for s in samples):
            raise ValueError("a bridge batch needs every sample's detector crop")
        crop = torch.zeros(len(samples), samples[0].crop.shape[0], samples[0].crop.shape[1], longest)
        for row, s in enumerate(samples):
            crop[row, :, :, : steps[row]] = torch.from_numpy(s.crop.astype(np.float32))
    return BranchInput(features, valid, crop), steps


def ctc_loss(logits: torch.Tensor, samples: Sequence[WordSample], steps: list[int]) -> torch.Tensor:
    """Mean CTC loss (per target character) of (N, T, V) logits against the samples' targets."""
    targets = [torch.tensor(s.target, dtype=torch.long) for s in samples]
    log_probs = F.log_softmax(logits, -1).transpose(0, 1)  # (T, N, V)
    return F.ctc_loss(
        log_probs,
        torch.cat(targets),
        torch.tensor(steps),
        torch.tensor([len(t) for t in targets]),
        blank=0,
        reduction="mean",
        zero_infinity=True,
    )


def train_branch(
    branch: TextBranch,
    samples: Sequence[WordSample],
    epochs: int = 8,
    batch_size: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    seed: int = 0,
    validation: Sequence[WordSample] | None = None,
) -> list[dict]:
    """AdamW with a cosine schedule on the CTC loss; returns one record per epoch (loss, accuracy).

    Samples without a target (characters outside the dictionary) are left out. With ``validation``,
    the weights of the epoch with the best held-apart word accuracy are kept (the last on ties).
    """
    usable = [s for s in samples if s.target is not None]
    if not usable:
        raise ValueError("no training samples with a transcription the recogniser's dictionary can spell")
    with_crops = branch.bridge is not None
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    trainable = [p for p in branch.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=lr, weight_decay=weight_decay)
    total = epochs * math.ceil(len(usable) / batch_size)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda i: 0.5 * (1 + math.cos(math.pi * min(i, total) / total))
    )
    history, best, best_state = [], -1.0, None
    for epoch in range(epochs):
        branch.train()
        order = torch.randperm(len(usable), generator=generator).tolist()
        losses, start = [], time.perf_counter()
        for first in range(0, len(order), batch_size):
            batch = [usable[i] for i in order[first : first + batch_size]]
            inputs, steps = collate(batch, with_crops)
            loss = ctc_loss(branch(inputs), batch, steps)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            scheduler.step()
            losses.append(float(loss.detach()))
        record = {"epoch": epoch + 1, "loss": float(np.mean(losses)), "seconds": round(time.perf_counter() - start, 1)}
        if validation:
            record.update(word_accuracy(branch, validation))
            if record["accuracy"] >= best:
                best = record["accuracy"]
                best_state = {k: v.detach().clone() for k, v in branch.state_dict().items()}
        log.info("text branch epoch %s", record)
        history.append(record)
    if best_state is not None:
        branch.load_state_dict(best_state)
    branch.eval()
    return history


def predict(branch: TextBranch | None, samples: Sequence[WordSample], batch_size: int = 64) -> list[str]:
    """Greedy CTC readings of cached samples; ``branch`` None = the recogniser as shipped."""
    texts = []
    with torch.no_grad():
        for first in range(0, len(samples), batch_size):
            batch = samples[first : first + batch_size]
            inputs, steps = collate(batch, branch is not None and branch.bridge is not None)
            logits = head_logits(inputs.features) if branch is None else branch.eval()(inputs)
            texts += greedy_decode(logits, steps)
    return texts


def word_accuracy(branch: TextBranch | None, samples: Sequence[WordSample]) -> dict:
    """Share of samples read exactly (``accuracy``) and case-insensitively (``accuracy_nocase``), in %."""
    if not samples:
        raise ValueError("no samples to score")
    texts = predict(branch, samples)
    exact = np.mean([t == s.text for t, s in zip(texts, samples)])
    nocase = np.mean([t.upper() == s.text.upper() for t, s in zip(texts, samples)])
    return {"accuracy": round(100 * float(exact), 2), "accuracy_nocase": round(100 * float(nocase), 2)}


def synthetic_scene_pairs(root: str | Path) -> list[tuple[Path, Path]]:
    """(image, ICDAR gt) pairs of a synthetic building: ``root/<side>/*.jpg`` with ``root/gts/<side>/<stem>.txt``."""
    root = Path(root)
    pairs = []
    for side in ("database", "queries"):
        for image in sorted((root / side).glob("*.jpg")):
            gt = root / "gts" / side / f"{image.stem}.txt"
            if gt.is_file():
                pairs.append((image, gt))
    if not pairs:
        raise FileNotFoundError(f"{root}: no views with ground truth (expected database/*.jpg and gts/database/*.txt)")
    return pairs


def _cached(path: Path, build):
    import pickle

    from textinplace.atomic import write_atomically

    if path.is_file():
        with path.open("rb") as handle:
            return pickle.load(handle)
    value = build()
    write_atomically(path, lambda tmp: Path(tmp).write_bytes(pickle.dumps(value, protocol=4)))
    return value


def fit_text_branches(
    words_root: str | Path,
    out: str | Path,
    scenes: Sequence[str | Path] = (),
    modes: Sequence[str] = ("adapter", "bridge"),
    held_share: float = 0.12,
    val_share: float = 0.08,
    epochs: int = 8,
    batch_size: int = 32,
    lr: float = 1e-3,
    det_side: int = 960,
    seed: int = 0,
    reuse: bool = True,
    pairs: int = 0,
) -> dict:
    """Train the adapter (word crops) and the bridge (word crops + scenes), writing ``out/text_<mode>.pt``.

    The word crops are split once (``seed``): ``held_share`` held apart for the final word accuracy,
    ``val_share`` of the rest to pick the epoch, the remainder to train, with ``pairs`` two-word lines
    made from the training crops (:func:`word_pairs`). The bridge starts from the
    trained adapter. Frozen features are cached in ``out`` (delete the ``cache-*.pkl`` files to redo);
    with ``reuse``, a mode whose weights file is already in ``out`` is loaded, not trained again.

    Returns:
        {"split": sizes, "held_apart": {mode: word accuracy}, "history": {mode: epochs}, "weights": paths}.
    """
    from textinplace.text.spotter import PPOCRDetector

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    detector = PPOCRDetector(det_side)
    items = read_word_list(words_root)
    words = _cached(out / "cache-words.pkl", lambda: lone_word_samples(items, detector, scene_scale=det_side / 1280))
    rest, held = holdout_split(len(words), held_share, seed)
    fit_idx, val_idx = holdout_split(len(rest), val_share, seed + 1)
    train = [words[i] for i in rest[fit_idx]]
    if pairs:
        fit_items = [items[i] for i in rest[fit_idx]]
        train += _cached(
            out / f"cache-pairs-{pairs}.pkl",
            lambda: lone_word_samples(word_pairs(fit_items, pairs, seed), detector, scene_scale=det_side / 1280),
        )
    val = [words[i] for i in rest[val_idx]]
    held_apart = [words[i] for i in held]
    scene_words: list[WordSample] = []
    for number, root in enumerate(scenes):
        views = synthetic_scene_pairs(root)
        scene_words += _cached(out / f"cache-scenes-{number}.pkl", lambda v=views: scene_samples(v, detector))
    report: dict = {
        "split": {
            "train": len(train),
            "pairs": pairs,
            "val": len(val),
            "held_apart": len(held_apart),
            "scene_words": len(scene_words),
        },
        "held_apart": {"off": word_accuracy(None, held_apart)},
        "history": {},
        "weights": {},
    }
    previous: TextBranch | None = None
    for mode in modes:
        path = out / f"text_{mode}.pt"
        if path.is_file() and reuse:
            branch = TextBranch.load(path)
            report["history"][mode] = f"reused {path} (delete it to train again)"
        else:
            branch = TextBranch(mode)
            if previous is not None:
                branch.adapter.load_state_dict(previous.adapter.state_dict())
            samples = train + (scene_words if mode == "bridge" else [])
            report["history"][mode] = train_branch(branch, samples, epochs, batch_size, lr, seed=seed, validation=val)
            branch.save(path)
        report["held_apart"][mode] = word_accuracy(branch, held_apart)
        report["weights"][mode] = str(path)
        previous = branch
        log.info("%s: held-apart %s", mode, report["held_apart"][mode])
    return report
