"""Training the VPR branch on cached features of the frozen M1 (issue 5).

from textinplace.training import TrainConfig, train
best = train(TrainConfig(source="videos", data="ie-tower/dataset.csv", labels=("floor3", "floor5"),
                         out_dir="runs/ppocr-boq", model=ModelConfig(backbone="ppocr", aggregator="boq")))
Extractor(ModelConfig(backbone="ppocr", aggregator="boq", checkpoint=str(best)))
"""

from textinplace.training.cache import FeatureCache
from textinplace.training.config import TrainConfig
from textinplace.training.loop import train
from textinplace.training.samples import (
    Samples,
    gsv_cities_samples,
    load_samples,
    pose_class,
    pose_samples,
    video_class,
    video_samples,
)
from textinplace.training.validation import RetrievalSet

__all__ = [
    "FeatureCache",
    "RetrievalSet",
    "Samples",
    "TrainConfig",
    "gsv_cities_samples",
    "load_samples",
    "pose_class",
    "pose_samples",
    "train",
    "video_class",
    "video_samples",
]
