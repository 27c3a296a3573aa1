"""Training engine: the recipe (``TrainConfig``) and the trainer (CPU bf16, CUDA AMP, DDP)."""

from activescrew.detection.engine.config import TrainConfig

__all__ = ["TrainConfig"]
