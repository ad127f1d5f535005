"""Extraction spread over workers (optional extras); the map is still written by one process."""

from textinplace.distributed.ray_index import build_map_on_ray

__all__ = ["build_map_on_ray"]
