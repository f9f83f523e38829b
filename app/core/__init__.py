"""The similar place prior algorithm as pure functions on NumPy arrays (no I/O, no torch, no HTTP)."""

from app.core.checks import CoreInputError
from app.core.fusion import FusionResult, similar_place_fusion

__all__ = ["CoreInputError", "FusionResult", "similar_place_fusion"]
