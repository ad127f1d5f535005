"""VPR-branch checkpoints: the project's own format, and the state dicts of BoQ / TextInPlace releases.

Our format is a dict ``{"format": FORMAT, "backbone", "aggregator", "state_dict", "card"}`` whose
``state_dict`` keys carry the part name (``vpr_branch.`` and, for ResNet-50, ``m1.``). A bare state
dict, one wrapped in ``state_dict``/``model_state_dict`` (the authors' training script), keys with the
``module.`` prefix of DataParallel, and the Bag-of-Queries ResNet-50 names are all read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from textinplace.atomic import write_atomically
from textinplace.backbones.base import Backbone
from textinplace.config import checkpoint_file

FORMAT = "textinplace-vpr/1"


class CheckpointError(ValueError):
    """A checkpoint that does not fit the configured model; the message says what to do."""


def resolve_checkpoint(name_or_path: str) -> Path:
    """A checkpoint by path, or by the name of one shipped in ``textinplace/weights/``."""
    try:
        return checkpoint_file(name_or_path)
    except FileNotFoundError as error:
        raise CheckpointError(str(error)) from error


def save_checkpoint(path: str | Path, backbone: Backbone, aggregator: str, card: dict[str, Any]) -> Path:
    """Write ``backbone``'s parts atomically in the project's format with a model card."""
    state = {f"{name}.{k}": v for name, part in backbone.parts().items() for k, v in part.state_dict().items()}
    payload = {"format": FORMAT, "backbone": backbone.name, "aggregator": aggregator, "state_dict": state, "card": card}
    return write_atomically(path, lambda tmp: torch.save(payload, tmp))


def _unwrap(payload: Any) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    meta: dict[str, Any] = {}
    if isinstance(payload, dict) and payload.get("format") == FORMAT:
        meta = {k: payload.get(k) for k in ("backbone", "aggregator", "card")}
        payload = payload["state_dict"]
    for key in ("model_state_dict", "state_dict"):
        if isinstance(payload, dict) and isinstance(payload.get(key), dict):
            payload = payload[key]
    if not isinstance(payload, dict) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise CheckpointError("not a state dict of tensors")
    return {k.removeprefix("module."): v for k, v in payload.items()}, meta


def load_checkpoint(path: str | Path, backbone: Backbone, aggregator: str) -> dict[str, Any]:
    """Load a checkpoint into ``backbone``'s parts; returns its model card ({} for foreign files). A checkpoint
    of a non-native head (``card["head"]``) replaces ``backbone.vpr_branch`` with that head.

    Raises:
        CheckpointError: unreadable file, another backbone or aggregator, or keys/shapes that differ.
    """
    path = resolve_checkpoint(str(path))
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        state, meta = _unwrap(payload)
    except CheckpointError as error:
        raise CheckpointError(f"{path}: {error}; pass a TextInPlace, BoQ or textinplace checkpoint") from error
    except Exception as error:  # torch raises many types for a damaged or foreign file
        raise CheckpointError(f"{path}: cannot be read as a torch checkpoint ({error})") from error
    for field, wanted in (("backbone", backbone.name), ("aggregator", aggregator)):
        if meta.get(field) and meta[field] != wanted:
            raise CheckpointError(
                f"{path}: trained for {field} '{meta[field]}', but the configuration uses '{wanted}'; "
                f"set {field}={meta[field]} or pass another checkpoint"
            )
    spec = (meta.get("card") or {}).get("head")
    if spec:  # a head lighter than the backbone's own branch (textinplace.vpr.heads), rebuilt from its spec
        from textinplace.vpr.heads import build_branch

        backbone.vpr_branch = build_branch(spec)
    if backbone.name == "resnet50":
        from textinplace.backbones.resnet50 import boq_key_map

        state = boq_key_map(state)
    parts = backbone.parts()
    expected = {f"{n}.{k}": v for n, part in parts.items() for k, v in part.state_dict().items()}
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{path}: does not fit the {backbone.name}/{aggregator} model "
            f"(missing {missing[:3]}, unexpected {unexpected[:3]}, other shapes {wrong[:3]}); "
            "check the backbone and aggregator it was trained with"
        )
    for name, part in parts.items():
        prefix = f"{name}."
        part.load_state_dict({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)})
    return dict(meta.get("card") or {})
