"""M1's features cached on disk: M1 is frozen, so each image (and each augmented copy) goes through it once.

Layout: ``ROOT/<model key>/<image key>_<copy>.npy``, each a float16 ``(C, h, w)`` array of the stage the
VPR branch reads. The model key hashes what M1's output depends on (backbone, image sides, stage, M1's
weights where a checkpoint holds them, the augmentation); the image key hashes the file's bytes, so a copy
of the data (new paths, new file times) keeps its cache and a changed image gets new features. Copy 0 is the
image itself, exactly what :class:`~textinplace.api.Extractor` feeds the VPR branch; copies 1..n are
:func:`augment`-ed with a generator seeded by (AUGMENT_SEED, copy, image key), so the copies are fixed per
image content and one cache serves every run, training seed and split.
Files are written atomically, so an interrupted caching resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from textinplace.atomic import write_atomically
from textinplace.backbones.base import Backbone
from textinplace.config import ModelConfig
from textinplace.images import load_image
from textinplace.training.augment import VERSION as AUGMENT_VERSION
from textinplace.training.augment import augment

AUGMENT_SEED = 0


def _digest(payload: object) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _tensor_digest(module: torch.nn.Module) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


IMAGE_KEY = "sha256 of the file's bytes"  # part of the model key: a cache keyed otherwise is another folder


def image_key(path: Path) -> str:
    """A key of the file's content: the same for a copy anywhere, another one when a byte changes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()[:32]


class FeatureCache:
    """M1 features of ``backbone`` for any image and copy, computed on first use.

    Args:
        root: the cache folder (shared between runs; one subfolder per model key).
        backbone: supplies M1 (:meth:`Backbone.shared`) and the stage its VPR branch reads.
        model: the model configuration ``backbone`` was built from (part of the key).
    """

    def __init__(self, root: str | Path, backbone: Backbone, model: ModelConfig):
        self.backbone = backbone
        self.stage = int(getattr(backbone.vpr_branch, "stage", -1))
        m1 = backbone.parts().get("m1")
        m1_digest = _tensor_digest(m1) if m1 is not None else None
        key = {
            "backbone": backbone.name,
            "vpr_side": model.vpr_side,
            "det_side": model.det_side,
            "stage": self.stage,
            "m1": m1_digest,
            "augment": AUGMENT_VERSION,
            "seed": AUGMENT_SEED,
            "image_key": IMAGE_KEY,
        }
        self.dir = Path(root) / f"{backbone.name}-{_digest(key)}"
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "key.json").write_text(json.dumps(key, indent=1))
        self._keys: dict[Path, str] = {}

    def key(self, path: Path) -> str:
        """:func:`image_key` of ``path``, read once per path and cache object."""
        if path not in self._keys:
            self._keys[path] = image_key(path)
        return self._keys[path]

    def file(self, path: Path, copy: int) -> Path:
        return self.dir / f"{self.key(path)}_{copy}.npy"

    def compute(self, path: Path, copy: int) -> np.ndarray:
        """M1's (C, h, w) float16 features of copy ``copy`` of the image at ``path``."""
        image = load_image(path)
        if copy:
            rng = np.random.default_rng([AUGMENT_SEED, copy, int(self.key(path)[:16], 16)])
            image = augment(image, rng)
        features = self.backbone.shared(image)[self.stage][0].float().numpy().astype(np.float16)
        if not np.isfinite(features).all():
            raise ValueError(f"{path}: M1 features overflow float16; the cache cannot hold this backbone's output")
        return features

    def ensure(self, paths: Sequence[Path], copies: int, progress: bool = True, desc: str = "caching M1") -> None:
        """Compute and store every missing (image, copy) for copies ``0 .. copies - 1``."""
        todo = [(Path(p), c) for p in paths for c in range(copies) if not self.file(Path(p), c).is_file()]
        for path, copy in tqdm(todo, desc=desc, unit="img", disable=not progress or not todo):
            features = self.compute(path, copy)
            write_atomically(self.file(path, copy), lambda tmp, features=features: _save_npy(tmp, features))

    def load(self, path: Path, copy: int = 0) -> np.ndarray:
        """The cached (C, h, w) float16 features (computed now if missing)."""
        target = self.file(Path(path), copy)
        if not target.is_file():
            self.ensure([Path(path)], copy + 1, progress=False)
        return np.load(target)

    def batch(self, paths: Sequence[Path], copies: Sequence[int]) -> torch.Tensor:
        """(B, C, h, w) float32 features; maps of another size (images of another size) are resized
        bilinearly to the most common one."""
        maps = [torch.from_numpy(self.load(p, c).astype(np.float32)) for p, c in zip(paths, copies)]
        shapes = [m.shape for m in maps]
        common = max(set(shapes), key=shapes.count)
        maps = [m if m.shape == common else F.interpolate(m[None], size=common[1:], mode="bilinear")[0] for m in maps]
        return torch.stack(maps)


def _save_npy(path: str, array: np.ndarray) -> None:
    with open(path, "wb") as handle:  # a file object, so numpy adds no ".npy" to the temporary name
        np.save(handle, array)
