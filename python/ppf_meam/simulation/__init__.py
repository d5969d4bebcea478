"""Synthetic bin-picking scenes: piles of parts in a bin, a structured-light 3D sensor's
organized cloud and a calibrated 2D camera's images under light conditions A/B/C/D."""

from .camera import Camera, look_at
from .pile import Bin, Pile, PileError, drop_parts
from .render import LIGHT_CONDITIONS, MATERIALS, Material, SensorParams
from .scene import Rig, SimulatedScene, default_rig, simulate_scene

__all__ = [
    "Bin",
    "Camera",
    "LIGHT_CONDITIONS",
    "MATERIALS",
    "Material",
    "Pile",
    "PileError",
    "Rig",
    "SensorParams",
    "SimulatedScene",
    "default_rig",
    "drop_parts",
    "look_at",
    "simulate_scene",
]
