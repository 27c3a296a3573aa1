"""Detection datasets: LabelImg Pascal VOC, YOLO (Roboflow/ultralytics) and COCO readers, augmentation."""

from activescrew.detection.data.common import AnnotationError, AnnotationWarning, Sample
from activescrew.detection.data.dataset import (
    DatasetIndex,
    EvalDataset,
    TrainDataset,
    collate,
    detect_format,
    load_dataset,
    load_datasets,
    samples_to_coco,
    split_samples,
)

__all__ = [
    "AnnotationError",
    "AnnotationWarning",
    "DatasetIndex",
    "EvalDataset",
    "Sample",
    "TrainDataset",
    "collate",
    "detect_format",
    "load_dataset",
    "load_datasets",
    "samples_to_coco",
    "split_samples",
]
