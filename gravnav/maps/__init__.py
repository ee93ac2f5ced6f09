"""Gravity maps: the regular grid, readers, the multi-scale pyramid, suitability."""

from gravnav.maps.grid import GravityMap

__all__ = ["GravityMap"]
