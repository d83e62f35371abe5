"""The synthetic driving world: its scene and camera path, generated from a seed.

A camera drives along a road (ground plane with lane markings) between building facades at
varying distances, past parked cars and poles, among independently moving cars, under a far
sky. Every object is an axis-aligned box (buildings, cars, poles); moving cars translate
along z at a constant velocity per frame: oncoming ones in the other lane, the others going the
camera's way and always ahead of it.

World frame: x right, y down, z forward at the start; the ground is y = +1.65 m (KITTI's
camera height). Camera-to-world poses; intrinsics KITTI-like scaled to the resolution
(fx = 0.58 W, fy = 1.92 H, centre at the image centre).
"""
import math
from dataclasses import dataclass

import numpy as np
import torch

CAMERA_HEIGHT = 1.65
STEREO_BASELINE = 0.54
SKY_DEPTH = 1000.0           # depth of sky pixels (finite, beyond every evaluation cap)
ROAD_HALF_WIDTH = 4.0
LANE_X = 1.75                # the camera drives in the right lane
GROUND_ID, SKY_ID = 0, -1


@dataclass
class WorldOptions:
    """Generation parameters (all part of the cache key)."""

    speed_range: tuple = (0.5, 1.5)      # metres per frame
    max_yaw_deg: float = 2.5              # gentle turns
    # 4 (two oncoming): 4% of the pixels on moving cars, against about 9% in KITTI 2015. Closer shares
    # cost the other tasks at the default run's length (docs/results.md, "The synthetic world").
    num_moving_cars: int = 4
    supersampling: int = 2                # s x s samples per pixel for the images (odd s: the centre one is the GT)
    stereo: bool = True


@dataclass
class Box:
    """An axis-aligned box of the world: a building, a car or a pole."""

    lo: np.ndarray      # (3,) min corner at frame 0 (world)
    hi: np.ndarray      # (3,) max corner at frame 0
    colour: np.ndarray  # (3,)
    kind: str           # "building", "car", "pole"
    velocity: np.ndarray  # (3,) metres per frame (zeros for static)


def make_world(seed: int, num_frames: int, options: WorldOptions) -> tuple[np.ndarray, list[Box]]:
    """The world of a seed: camera-to-world poses (num_frames, 4, 4) float64 of a camera that
    only yaws, and the boxes (at frame 0; a box at frame i is offset by i * velocity)."""
    rng = np.random.default_rng(seed)
    # Camera path: smoothly varying speed and yaw.
    phase, period = rng.uniform(0, 2 * math.pi), rng.uniform(40, 90)
    lo_s, hi_s = options.speed_range
    speeds = lo_s + (hi_s - lo_s) * (0.5 + 0.5 * np.sin(2 * math.pi * np.arange(num_frames) / rng.uniform(30, 80) + rng.uniform(0, 6)))
    yaws = math.radians(options.max_yaw_deg) * np.sin(2 * math.pi * np.arange(num_frames) / period + phase)
    positions = np.zeros((num_frames, 3))
    positions[0] = (LANE_X, 0.0, 0.0)
    for i in range(1, num_frames):
        positions[i] = positions[i - 1] + speeds[i - 1] * np.array([math.sin(yaws[i - 1]), 0.0, math.cos(yaws[i - 1])])
    poses = np.zeros((num_frames, 4, 4))
    for i, (p, yaw) in enumerate(zip(positions, yaws)):
        c, s = math.cos(yaw), math.sin(yaw)
        poses[i, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        poses[i, :3, 3] = p
        poses[i, 3, 3] = 1
    z_end = positions[-1, 2] + 150
    boxes = []
    for side in (-1, 1):
        z = -30.0
        while z < z_end:          # building blocks with gaps, at varying setbacks
            length = rng.uniform(8, 22)
            face = ROAD_HALF_WIDTH + rng.uniform(2.5, 9)
            height = rng.uniform(5, 16)
            x0, x1 = (face, face + 8) if side > 0 else (-face - 8, -face)
            boxes.append(Box(np.array([x0, CAMERA_HEIGHT - height, z]), np.array([x1, CAMERA_HEIGHT, z + length]),
                             rng.uniform(0.25, 0.85, 3), "building", np.zeros(3)))
            z += length + rng.uniform(0, 6)
        z = rng.uniform(0, 10)
        while z < z_end:          # parked cars
            x = side * (ROAD_HALF_WIDTH + 0.9)
            boxes.append(Box(np.array([x - 0.9, CAMERA_HEIGHT - 1.5, z]), np.array([x + 0.9, CAMERA_HEIGHT, z + 4.2]),
                             rng.uniform(0.1, 0.9, 3), "car", np.zeros(3)))
            z += 4.2 + rng.uniform(3, 25)
        z = rng.uniform(0, 15)
        while z < z_end:          # poles
            x = side * (ROAD_HALF_WIDTH + 1.8)
            boxes.append(Box(np.array([x - 0.12, CAMERA_HEIGHT - 5.5, z]), np.array([x + 0.12, CAMERA_HEIGHT, z + 0.24]),
                             np.array([0.55, 0.55, 0.6]), "pole", np.zeros(3)))
            z += rng.uniform(12, 30)
    for k in range(options.num_moving_cars):
        # The first four: same direction in the camera's lane and oncoming in the other, alternately;
        # the others: traffic ahead in either lane (world motion the HMP must find, at small image motion).
        oncoming = k < 4 and k % 2 == 1
        if k < 4:
            x = -LANE_X if oncoming else LANE_X + rng.uniform(-0.3, 0.3)
        else:
            x = (LANE_X if rng.uniform() < 0.5 else -LANE_X) + rng.uniform(-0.3, 0.3)
        z = rng.uniform(10, 45) + (30 if oncoming else 0)
        v = -rng.uniform(0.4, 1.2) if oncoming else rng.uniform(0.2, 1.8)
        if not oncoming:   # a car going the camera's way keeps ahead of it (its rear 5 m beyond the camera)
            v = max([v] + [(positions[i, 2] + 5 - z) / i for i in range(1, num_frames)])
        boxes.append(Box(np.array([x - 0.9, CAMERA_HEIGHT - 1.5, z]), np.array([x + 0.9, CAMERA_HEIGHT, z + 4.2]),
                         rng.uniform(0.1, 0.95, 3), "car", np.array([0.0, 0.0, v])))
    return poses, boxes



def intrinsics(height: int, width: int) -> torch.Tensor:
    """K (3, 3) float32 of a height x width view of the world."""
    return torch.tensor([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1.0]])
