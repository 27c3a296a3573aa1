"""Simulated disassembly cell: UR10e, eye-in-hand D435 and procedurally generated battery packs (MuJoCo)."""

from activescrew.sim.cell import ScrewTruth, SimArm, SimCamera, SimCell
from activescrew.sim.config import ColourConfig, DepthNoiseConfig, RenderConfig, SimConfig, TexturedPlane

__all__ = [
    "ColourConfig",
    "DepthNoiseConfig",
    "RenderConfig",
    "ScrewTruth",
    "SimArm",
    "SimCamera",
    "SimCell",
    "SimConfig",
    "TexturedPlane",
]
