"""Models shipped with the package."""

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
# The default detector: YOLOX-nano trained on simulated packs (see MODEL_CARD.md beside it).
DEFAULT_WEIGHTS = MODELS_DIR / "yolox_nano_sim.safetensors"
# The default box refiner: tightens the post-detection boxes of that detector from RGB-D crops.
DEFAULT_BOX_REFINER = MODELS_DIR / "box_refiner_sim.safetensors"
# The default detection verifier: rescores that detector's boxes in the map's views from RGB-D crops.
DEFAULT_VERIFIER = MODELS_DIR / "verifier_sim.safetensors"
