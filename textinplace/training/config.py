"""The one typed configuration of a training run of the VPR branch."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from textinplace.config import ModelConfig

SourceName = Literal["gsv", "poses", "videos"]
HeadName = Literal["native", "boq", "linear", "conv"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; ``train(config)`` is reproducible from it.

    Data (see :mod:`textinplace.training.samples`):
        source: ``gsv`` (GSV-Cities layout), ``poses`` (an evaluation-layout folder, or a CSV
            ``path,x,y,heading[,floor]``; CosPlace-style classes) or ``videos`` (a folder, or a CSV with an
            ``image_path`` column like IE Tower's ``dataset.csv``, of ``<video>_frame_<n>`` images; a class is
            a window of consecutive frames of one video).
        data: the GSV-Cities root, the folder or the CSV; ``poses``: also several folders/CSVs (one building
            each; classes never span two) or a training set's root (``textinplace synth-train``).
        cities: ``gsv``: the ``Dataframes/<city>.csv`` to read (all when empty).
        labels: ``videos`` from a CSV with a ``label`` column: keep these labels only (e.g. training floors).
        floors: ``poses``: keep these floors only (all when empty).
        cell_m, heading_deg: ``poses``: class = (floor, x // cell_m, y // cell_m, heading // heading_deg).
            The paper sets M = 2 and "alpha = 3" without a unit; CosPlace's alpha is in degrees (30 by
            default) and 3 degrees would leave almost every class with one image, so 30 degrees is the default.
        window: ``videos``: frames ``n`` with the same ``(n - 1) // window`` of one video form a class.
        min_images: classes with fewer distinct images are dropped (GSV-Cities' min_img_per_place).

    Validation (never a test split):
        val_dir: an evaluation-layout folder (database/, queries/): Recall@K after each epoch, the mean of
            R@1 and R@5 is what early stopping maximises; without it the training loss is monitored instead.
        val_exclude: an exclusion CSV for ``val_dir`` (query name, database name pairs to ignore).
        val_threshold_m: the positive distance of the validation (same floor and within this distance).

    Model:
        model: backbone (``ppocr``, ``effnet``, ``resnet50``), image sides, the aggregator of the ``native``
            head, and ``checkpoint``: weights to start from (fine-tuning; required for ``resnet50``).
        head: ``native`` = the backbone's own VPR branch for ``model.aggregator`` (what ``Extractor`` builds,
            so its checkpoints load today); ``boq`` = BoQ with the sizes below; ``linear`` = GeM then a
            linear projection to ``head_dim``; ``conv`` = a 1x1 convolution to ``head_dim`` + ReLU, then GeM.
        head_dim, boq_queries, boq_layers, boq_rows: sizes of the non-native heads (``boq``: ``head_dim`` is
            the projection width, a multiple of 64; the descriptor is ``head_dim * boq_rows``). ``head_dim``
            None = M1's channels; a square ``linear`` or ``conv`` projection starts as the identity, so
            training starts from training-free GeM.

    Feature cache:
        cache_dir: where M1's features are cached (default ``out_dir/features``); share it between runs.
        augmentations: augmented copies cached per training image besides the image itself.

    Optimisation (the paper's: 64 places x 4 images, AdamW 1e-4, LinearLR 1 -> 0.2, 10 epochs, patience 3):
        places_per_batch, images_per_place: P and K of a batch.
        iterations_per_epoch: None = one pass over the classes per epoch (GSV-Cities' definition).
    """

    source: SourceName
    data: str | tuple[str, ...]
    out_dir: str
    cities: tuple[str, ...] = ()
    labels: tuple[str, ...] = ()
    floors: tuple[int, ...] = ()
    cell_m: float = 2.0
    heading_deg: float = 30.0
    window: int = 5
    min_images: int = 4
    val_dir: str | None = None
    val_exclude: str | None = None
    val_threshold_m: float = 10.0
    model: ModelConfig = field(default_factory=ModelConfig)
    head: HeadName = "native"
    head_dim: int | None = None
    boq_queries: int = 16
    boq_layers: int = 1
    boq_rows: int = 4
    cache_dir: str | None = None
    augmentations: int = 2
    places_per_batch: int = 64
    images_per_place: int = 4
    lr: float = 1e-4
    weight_decay: float = 1e-4
    end_lr_factor: float = 0.2
    epochs: int = 10
    iterations_per_epoch: int | None = None
    patience: int = 3
    seed: int = 0
    device: str = "auto"
    num_threads: int | None = None
    progress: bool = True

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k != "model"}
        return cls(model=ModelConfig(**data.get("model", {})), **fields)

    def resolved_device(self) -> str:
        """``auto`` -> ``cuda`` when a GPU is visible, else ``cpu``."""
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"


# fields that may change when a run is resumed (they do not change what is learnt)
RESUMABLE_CHANGES = frozenset({"patience", "device", "num_threads", "progress", "cache_dir"})
