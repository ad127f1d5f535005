"""``train(config)``: the VPR branch trained on cached M1 features with the multi-similarity loss.

Files in ``out_dir``: ``best.pt`` (the project's checkpoint format with a model card: what
``ModelConfig(checkpoint=...)`` loads), ``state.pt`` (everything to resume: the branch, AdamW and LinearLR
states, the epoch, the early-stopping counters), ``history.jsonl`` (one line per epoch) and ``train.log``.
"""

from __future__ import annotations

import json
import logging
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pytorch_metric_learning import distances, losses, miners
from tqdm import tqdm

from textinplace.atomic import write_atomically
from textinplace.training.cache import FeatureCache
from textinplace.training.config import RESUMABLE_CHANGES, TrainConfig
from textinplace.training.heads import aggregator_name, head_spec, trainable_backbone
from textinplace.training.sampler import epoch_batches, iterations_per_epoch
from textinplace.training.samples import Samples, load_samples
from textinplace.training.validation import RetrievalSet, branch_forward
from textinplace.vpr.branch import VPRBranch
from textinplace.vpr.checkpoint import save_checkpoint

log = logging.getLogger("textinplace.training")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def val_score(recalls: dict[str, float]) -> float:
    """What early stopping maximises: the mean of validation R@1 and R@5 (R@1 alone is too noisy on
    the few dozen queries a held-out floor has)."""
    return (recalls["R@1"] + recalls["R@5"]) / 2.0


def _save_state(payload: dict[str, Any], path: Path) -> None:
    write_atomically(path, lambda tmp: torch.save(payload, tmp))


def _check_resumable(saved: dict[str, Any], config: TrainConfig, path: Path) -> None:
    current = config.to_dict()
    keys = (set(saved) | set(current)) - RESUMABLE_CHANGES
    changed = sorted(k for k in keys if saved.get(k) != current.get(k))
    if changed:
        raise ValueError(
            f"{path}: was written by a run with other settings ({', '.join(changed)}); "
            "use the same settings to resume, or another out_dir to start afresh"
        )


def model_card(config: TrainConfig, samples: Samples, results: dict[str, Any]) -> dict[str, Any]:
    """The card stored in ``best.pt``: data, settings, measured results (plain types only)."""
    card: dict[str, Any] = {
        "trained_with": "textinplace.training",
        "data": {"source": config.source, "data": config.data, **samples.summary()},
        "settings": config.to_dict(),
        "results": results,
    }
    spec = head_spec(config)
    if spec is not None:
        card["head"] = spec
    return card


def _log_epoch(out: Path, history: list[dict[str, Any]], entry: dict[str, Any]) -> None:
    history.append(entry)
    with open(out / "history.jsonl", "a", encoding="utf-8") as handle:
        handle.write(json.dumps(entry) + "\n")
    log.info("epoch %d: %s", entry["epoch"], json.dumps(entry))


def _attach_log(out: Path) -> logging.Handler:
    handler = logging.FileHandler(out / "train.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    return handler


def step(
    branch: VPRBranch,
    features: torch.Tensor,
    labels: torch.Tensor,
    loss_fn: losses.BaseMetricLossFunction,
    miner: miners.BaseMiner,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> float:
    """One iteration on (B, C, h, w) cached features and (B,) class ids: mine pairs, multi-similarity loss,
    AdamW step, LinearLR step. Returns the loss."""
    branch.train()
    descriptors = branch_forward(branch, features)
    loss = loss_fn(descriptors, labels, miner(descriptors, labels))
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    scheduler.step()
    return float(loss.detach())


def train(config: TrainConfig) -> Path:
    """Train the VPR branch of ``config``; returns the path of the best checkpoint (``out_dir/best.pt``).

    Resumes from ``out_dir/state.pt`` when present (same settings required, see ``RESUMABLE_CHANGES``).
    Each epoch ends with the validation score (:func:`val_score`; without ``val_dir`` the negated mean
    training loss); the best epoch is kept and training stops after ``patience`` epochs without improvement. With
    validation the untrained head is epoch 0, so a head that never beats its start is returned untrained
    (for the identity-initialised heads: plain GeM).
    """
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    handler = _attach_log(out)
    try:
        return _train(config, out)
    finally:
        log.removeHandler(handler)
        handler.close()


def _train(config: TrainConfig, out: Path) -> Path:
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    device = config.resolved_device()
    seed_everything(config.seed)
    samples = load_samples(config)
    log.info("data: %s images in %s classes from %s", len(samples.paths), samples.num_classes, config.data)
    backbone = trainable_backbone(config)
    cache = FeatureCache(config.cache_dir or out / "features", backbone, config.model)
    copies = 1 + config.augmentations
    started = time.perf_counter()
    cache.ensure(samples.paths, copies, config.progress)
    log.info("feature cache %s ready in %.1f s", cache.dir, time.perf_counter() - started)
    validation = (
        RetrievalSet(config.val_dir, cache, config.val_exclude, config.val_threshold_m, config.progress)
        if config.val_dir
        else None
    )

    branch = backbone.vpr_branch.to(device).requires_grad_(True)
    iterations = config.iterations_per_epoch or iterations_per_epoch(samples.num_classes, config.places_per_batch)
    optimizer = torch.optim.AdamW(branch.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.LinearLR(
        optimizer, start_factor=1.0, end_factor=config.end_lr_factor, total_iters=config.epochs * iterations
    )
    cosine = distances.CosineSimilarity()
    loss_fn = losses.MultiSimilarityLoss(alpha=1.0, beta=50.0, base=0.0, distance=cosine)
    miner = miners.MultiSimilarityMiner(epsilon=0.1, distance=cosine)

    state_path, best_path = out / "state.pt", out / "best.pt"
    epoch, best, bad_epochs, history = 0, -float("inf"), 0, []
    if state_path.is_file():
        state = torch.load(state_path, map_location=device, weights_only=True)
        _check_resumable(state["config"], config, state_path)
        branch.load_state_dict(state["branch"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        epoch, best, bad_epochs, history = state["epoch"], state["best"], state["bad_epochs"], state["history"]
        log.info("resumed from %s at epoch %d (best %.4f)", state_path, epoch, best)
    else:
        (out / "history.jsonl").unlink(missing_ok=True)

    if validation is not None and not history:  # epoch 0: the untrained head is the first candidate
        entry = {"epoch": 0, "val": validation.recall(branch, device)}
        best = val_score(entry["val"])
        save_checkpoint(best_path, backbone, aggregator_name(config), model_card(config, samples, entry))
        _log_epoch(out, history, entry)

    while epoch < config.epochs and bad_epochs < config.patience:
        tick = time.perf_counter()
        batches = epoch_batches(
            samples.labels,
            config.places_per_batch,
            config.images_per_place,
            copies,
            iterations,
            np.random.default_rng([config.seed, epoch]),
        )
        bar = tqdm(batches, desc=f"epoch {epoch + 1}/{config.epochs}", unit="it", disable=not config.progress)
        losses_seen: list[float] = []
        for batch in bar:
            features = cache.batch([samples.paths[i] for i in batch.images], batch.copies).to(device)
            labels = torch.from_numpy(batch.labels).to(device)
            losses_seen.append(step(branch, features, labels, loss_fn, miner, optimizer, scheduler))
            bar.set_postfix(loss=f"{losses_seen[-1]:.4f}")
        train_s = time.perf_counter() - tick
        entry: dict[str, Any] = {
            "epoch": epoch + 1,
            "loss": float(np.mean(losses_seen)),
            "lr": scheduler.get_last_lr()[0],
            "iterations": len(batches),
            "train_s": round(train_s, 2),
        }
        if validation is not None:
            entry["val"] = validation.recall(branch, device)
        metric = val_score(entry["val"]) if validation is not None else -entry["loss"]
        epoch += 1
        if metric > best:
            best, bad_epochs = metric, 0
            results = {"epoch": epoch, "train_loss": entry["loss"], "val": entry.get("val")}
            save_checkpoint(best_path, backbone, aggregator_name(config), model_card(config, samples, results))
        else:
            bad_epochs += 1
        entry["epoch_s"] = round(time.perf_counter() - tick, 2)
        _log_epoch(out, history, entry)
        _save_state(
            {
                "config": config.to_dict(),
                "branch": branch.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": epoch,
                "best": best,
                "bad_epochs": bad_epochs,
                "history": history,
            },
            state_path,
        )
    if bad_epochs >= config.patience:
        log.info("early stop after epoch %d: no improvement in %d epochs", epoch, bad_epochs)
    if not best_path.is_file():  # epochs = 0 without validation: the untrained branch
        save_checkpoint(best_path, backbone, aggregator_name(config), model_card(config, samples, {"epoch": 0}))
    return best_path
