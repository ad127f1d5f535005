"""Fine-tuning the PP-OCRv6 recogniser itself on ICDAR 2015 word-train crops (issue 12): does it read more?

    python benchmarks/recognizer_finetune.py [--pairs 2000] [--tail-epochs 2] [--whole-steps 240]
        [--whole-lrs 2e-5] [--every 60] [--name recognizer_finetune]

The measure is word accuracy (case-insensitive) on the crops that ``holdout_split`` holds apart (536 of
4,468; one crop is 0.19 points), for the recogniser as shipped and along two trainings, each from the
shipped weights, on the other crops plus ``--pairs`` two-word lines made of them (``word_pairs``: the
detector hands the recogniser lines), CTC loss, AdamW with a cosine schedule, batches of one input width:

* **tail**: the SVTR neck and the CTC head (2.6 M weights), on the backbone's outputs computed once
  (the recogniser cut at its last pooling, in onnxruntime), lr 1e-4, batch 32, ``--tail-epochs`` epochs;
* **whole**: every weight (7.5 M; batch-norm statistics and the graph's constants frozen), on the crops
  themselves, batch 16, ``--whole-steps`` steps at each learning rate of ``--whole-lrs``.

Accuracy is measured every ``--every`` steps (tail: every epoch). One thread; ~20 min on the project's
machine. (The adapter and the bridge, trained on the same crops, are ``benchmarks/bridge.py``.)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from common import DATA, arguments, command, markdown_table, require, write

from textinplace.text.onnx_models import session
from textinplace.text.onnx_torch import OnnxModule
from textinplace.text.recognizer import LOGITS, TorchRecognizer, encode, greedy_decode, prepare, recognizer_model
from textinplace.training.text_branch import holdout_split, read_crop, read_word_list, word_pairs

BACKBONE_OUTPUT = "p2o.pd_op.pool2d.1.0"  # (N, 384, 1, W/8): the recogniser's backbone, before the SVTR neck

# one sample: (network input (3, 48, W) or backbone output (384, 1, W/8), target classes, resized width, text)
Sample = tuple[np.ndarray, list[int], int, str]


def crops_and_texts(indices: Sequence[int], items: Sequence) -> list[tuple[np.ndarray, str]]:
    """The BGR crops and transcriptions of ``items[i]`` ((path, text)) for ``indices``."""
    return [(read_crop(items[i][0]), items[i][1]) for i in indices]


def as_samples(pairs: list[tuple[np.ndarray, str]], transform: Callable[[np.ndarray], np.ndarray]) -> list[Sample]:
    """Each crop prepared alone (its own input width, as the spotter reads it), through ``transform``;
    crops the dictionary cannot spell are left out."""
    samples = []
    for crop, text in pairs:
        target = encode(text)
        if target is not None:
            batch, widths = prepare([crop])
            samples.append((transform(batch)[0], target, widths[0], text))
    return samples


def batches(samples: list[Sample], size: int, rng: np.random.Generator | None = None) -> list[list[Sample]]:
    """Samples grouped by input width (time steps never padded), in shuffled batches when ``rng`` is given."""
    groups: dict[int, list[Sample]] = {}
    for sample in samples:
        groups.setdefault(sample[0].shape[-1], []).append(sample)
    out = []
    for group in groups.values():
        order = rng.permutation(len(group)) if rng is not None else np.arange(len(group))
        out += [[group[i] for i in order[s : s + size]] for s in range(0, len(group), size)]
    if rng is not None:
        rng.shuffle(out)
    return out


def accuracy(logits_of: Callable[[torch.Tensor], torch.Tensor], held: list[Sample]) -> float:
    """Case-insensitive word accuracy (%) of held-apart samples."""
    correct = 0
    with torch.no_grad():
        for batch in batches(held, 32):
            logits = logits_of(torch.from_numpy(np.stack([s[0] for s in batch])))
            read = greedy_decode(logits)  # every time step, as rapidocr decodes
            correct += sum(r.upper() == s[3].upper() for r, s in zip(read, batch))
    return round(100.0 * correct / len(held), 2)


def train(
    logits_of: Callable[[torch.Tensor], torch.Tensor],
    params: list[torch.Tensor],
    samples: list[Sample],
    held: list[Sample],
    steps: int,
    lr: float,
    size: int,
    every: int,
) -> list[dict]:
    """CTC training of ``logits_of`` for ``steps`` batches (epochs of shuffled batches); the held-apart
    accuracy every ``every`` steps."""
    rng = np.random.default_rng(0)
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda i: 0.5 * (1 + math.cos(math.pi * min(i, steps) / steps))
    )
    plan: list[list[Sample]] = []
    history, losses, start = [], [], time.perf_counter()
    for step in range(1, steps + 1):
        if not plan:
            plan = batches(samples, size, rng)
        batch = plan.pop()
        log_probs = F.log_softmax(logits_of(torch.from_numpy(np.stack([s[0] for s in batch]))), -1).transpose(0, 1)
        loss = F.ctc_loss(
            log_probs,
            torch.tensor([c for s in batch for c in s[1]]),
            torch.tensor([log_probs.shape[0]] * len(batch)),  # every time step, padding included
            torch.tensor([len(s[1]) for s in batch]),
            zero_infinity=True,
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(float(loss.detach()))
        if step % every == 0 or step == steps:
            history.append(
                {
                    "step": step,
                    "loss": round(float(np.mean(losses[-every:])), 4),
                    "accuracy": accuracy(logits_of, held),
                    "seconds": round(time.perf_counter() - start),
                }
            )
            print(history[-1], flush=True)
    return history


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=2000, help="two-word training lines made of the crops")
    parser.add_argument("--tail-epochs", type=int, default=2)
    parser.add_argument("--whole-steps", type=int, default=240)
    parser.add_argument("--whole-lrs", default="2e-5")
    parser.add_argument("--every", type=int, default=60)
    parser.add_argument("--name", default="recognizer_finetune")
    args = arguments(parser, pairs=4, tail_epochs=1, whole_steps=1, every=1)
    torch.set_num_threads(int(os.environ.get("TEXTINPLACE_THREADS", "1")))
    root = require(DATA / "icdar2015-word-train")
    items = read_word_list(root)
    train_idx, held_idx = holdout_split(len(items))
    held_pairs = crops_and_texts(held_idx, items)
    train_pairs = crops_and_texts(train_idx, items)
    train_pairs += word_pairs([items[i] for i in train_idx], args.pairs, seed=0)
    runs, rows = [], []

    # the tail: SVTR neck + CTC head on the backbone outputs, computed once
    model = recognizer_model()
    backbone = session(onnx.utils.Extractor(model).extract_model([model.graph.input[0].name], [BACKBONE_OUTPUT]))
    tail_graph = onnx.utils.Extractor(model).extract_model([BACKBONE_OUTPUT], [LOGITS])
    held = as_samples(held_pairs, lambda batch: backbone.run(None, {"x": batch})[0])
    samples = as_samples(train_pairs, lambda batch: backbone.run(None, {"x": batch})[0])
    shipped_tail = OnnxModule(tail_graph, [LOGITS])
    shipped = accuracy(lambda x: shipped_tail(x)[LOGITS], held)
    rows.append(["as shipped", "-", "-", 0, "-", shipped])
    print("as shipped", shipped, flush=True)
    tail = OnnxModule(tail_graph, [LOGITS], trainable=True)
    epoch = len(batches(samples, 32))
    params = [p for p in tail.parameters() if p.requires_grad]
    history = train(lambda x: tail(x)[LOGITS], params, samples, held, args.tail_epochs * epoch, 1e-4, 32, epoch)
    runs.append({"trained": "tail", "lr": 1e-4, "weights": sum(p.numel() for p in params), "history": history})
    rows += [["tail (neck + head)", 1e-4, 32, h["step"], h["loss"], h["accuracy"]] for h in history]

    # the whole network on the crops themselves
    held = as_samples(held_pairs, lambda batch: batch)
    samples = as_samples(train_pairs, lambda batch: batch)
    for lr in (float(v) for v in args.whole_lrs.split(",")):
        whole = TorchRecognizer(trainable=True).eval()
        params = [p for p in whole.parameters() if p.requires_grad]
        history = train(lambda x, m=whole: m(x)[1], params, samples, held, args.whole_steps, lr, 16, args.every)
        runs.append({"trained": "whole", "lr": lr, "weights": sum(p.numel() for p in params), "history": history})
        rows += [["whole network", lr, 16, h["step"], h["loss"], h["accuracy"]] for h in history]

    header = ["trained", "lr", "batch", "step", "training CTC loss", "held-apart word accuracy %"]
    table = markdown_table(header, rows) + (
        f"\n\n{len(held)} held-apart ICDAR 2015 word-train crops, {len(samples)} training samples "
        f"({args.pairs} of them two-word lines); one thread.\n\nCommand: "
        f"`{command()}`"
    )
    write(args.name, {"command": " ".join(sys.argv), "shipped_accuracy": shipped, "runs": runs}, table)


if __name__ == "__main__":
    main()
