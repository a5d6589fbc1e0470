"""Spatial search shared by every density estimate (photon mapping, SPPM, VCM merging)."""

from .grid import HashGrid

__all__ = ["HashGrid"]
