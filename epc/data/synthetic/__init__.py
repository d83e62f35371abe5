"""A procedural driving world with exact ground truth: the built-in default data.

- world: the scene and camera path of a seed (WorldOptions, Box, make_world, intrinsics and
  the world's constants);
- render: ray casting, textures and shading, flow and occlusion ground truth, the on-disk
  cache (render_sequence, CACHE_VERSION, benchmark); the render thread count is
  ``epc.data.synthetic.render.RENDER_THREADS``;
- dataset: SyntheticSnippets, the torch Dataset of 3-frame snippets.

Each imports only the ones before it. ``python -m epc.data.synthetic`` prints the renderer's
frame rates.
"""
from .dataset import TEST_SEED_BASE, TRAIN_SEED_BASE, SyntheticSnippets
from .render import CACHE_VERSION, SUN, TEXTURE_SIZE, TOP_FACE, Hits, View, benchmark, cast, render_sequence, \
    screen_rectangles
from .world import (CAMERA_HEIGHT, GROUND_ID, LANE_X, ROAD_HALF_WIDTH, SKY_DEPTH, SKY_ID, STEREO_BASELINE, Box,
                    WorldOptions, intrinsics, make_world)

__all__ = ["CAMERA_HEIGHT", "STEREO_BASELINE", "SKY_DEPTH", "ROAD_HALF_WIDTH", "LANE_X", "GROUND_ID", "SKY_ID",
           "WorldOptions", "Box", "make_world", "intrinsics",
           "TEXTURE_SIZE", "TOP_FACE", "SUN", "Hits", "View", "cast", "screen_rectangles", "CACHE_VERSION",
           "render_sequence", "benchmark",
           "TRAIN_SEED_BASE", "TEST_SEED_BASE", "SyntheticSnippets"]
