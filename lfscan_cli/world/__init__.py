"""Voxel worlds, frames and formation geometry."""

from lfscan_cli.world.geometry import (
    BEARING_OFFSETS,
    NUM_BEARINGS,
    bresenham3d,
    bresenham3d_batch,
    formation_offset_vox,
    formation_offsets_table,
    line_is_clear,
    measured_line,
    measured_line_batch,
    orbit_arc_length_vox,
    orbit_arc_offsets,
    orbit_arc_vox,
)
from lfscan_cli.world.grid import World, WorldConfig, generate_world, load_world, save_world

__all__ = [
    "BEARING_OFFSETS",
    "NUM_BEARINGS",
    "World",
    "WorldConfig",
    "bresenham3d",
    "bresenham3d_batch",
    "formation_offset_vox",
    "formation_offsets_table",
    "generate_world",
    "line_is_clear",
    "load_world",
    "measured_line",
    "measured_line_batch",
    "orbit_arc_length_vox",
    "orbit_arc_offsets",
    "orbit_arc_vox",
    "save_world",
]
