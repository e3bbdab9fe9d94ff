"""The procedural scenes: `room` (the default, 4 x 3 x 2.6 m) and `studio` (6 x 4.5 x 3 m, more curved
objects). World frame: Z up, metres, floor at z = 0, room centred on x = y = 0."""

from __future__ import annotations

import functools
import math

import numpy as np

from .primitives import CHECKER, NOISE, STRIPES, Box, Cylinder, Rect, Sphere, Texture
from .scene import Scene
from .trajectory import OrbitTrajectory

__all__ = ["room", "studio", "SCENES", "fixed_scene"]


def _shell(size, floor: Texture, ceiling: Texture, walls: list[Texture]) -> list[Rect]:
    """Floor, ceiling and four walls of a box room of `size` (x, y, z) metres, all facing inwards.
    `walls` textures go to the walls at -x, +x, -y, +y."""
    hx, hy, hz = size[0] / 2.0, size[1] / 2.0, size[2] / 2.0
    up = np.array([0.0, 0.0, hz])
    rects = [
        Rect((0, 0, 0), (hx, 0, 0), (0, hy, 0), floor),
        Rect((0, 0, 2 * hz), (0, hy, 0), (hx, 0, 0), ceiling),
    ]
    for (centre, inward, half_width), tex in zip(
        [((-hx, 0, hz), (1, 0, 0), hy), ((hx, 0, hz), (-1, 0, 0), hy),
         ((0, -hy, hz), (0, 1, 0), hx), ((0, hy, hz), (0, -1, 0), hx)], walls):
        across = np.cross([0.0, 0.0, 1.0], inward) * half_width  # across x up = inward
        rects.append(Rect(centre, across, up, tex))
    return rects


def _picture_frame(wall_point, inward, width, height, frame: Texture, canvas: Texture,
                   bar=0.06, depth=0.035, canvas_depth=0.012) -> list[Box]:
    """A picture on a wall: four bars `depth` m proud of the wall around a canvas `canvas_depth` m
    proud, a relief of a few centimetres. `wall_point` is the centre on the wall surface, `inward` the
    wall's normal (horizontal)."""
    inward = np.asarray(inward, dtype=np.float64)
    yaw = math.atan2(-inward[1], -inward[0])  # the boxes' +x points into the wall: "+x" faces are open
    side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])  # the boxes' +y axis in the world
    up = np.array([0.0, 0.0, 1.0])
    at = np.asarray(wall_point, dtype=np.float64)

    def box(offset_side, offset_up, size, d, tex, open_faces):
        centre = at + inward * d / 2.0 + side * offset_side + up * offset_up
        return Box(tuple(centre), (d, size[0], size[1]), yaw, tex, open_faces)

    inner_w, inner_h = width - 2 * bar, height - 2 * bar
    return [
        box(0.0, (height - bar) / 2.0, (width, bar), depth, frame, ("+x",)),
        box(0.0, -(height - bar) / 2.0, (width, bar), depth, frame, ("+x",)),
        box((width - bar) / 2.0, 0.0, (bar, inner_h), depth, frame, ("+x", "+z", "-z")),
        box(-(width - bar) / 2.0, 0.0, (bar, inner_h), depth, frame, ("+x", "+z", "-z")),
        box(0.0, 0.0, (inner_w, inner_h), canvas_depth, canvas, ("+x", "+y", "-y", "+z", "-z")),
    ]


def room() -> Scene:
    """The default scene: a 4 x 3 x 2.6 m room with a sideboard (drawer fronts 2 cm proud), a bookcase
    with 3 cm shelf lips, a 15 cm step with a cube on it, a turned side table, two framed pictures,
    spheres and cylinders. 90 frames: one lap of 80 frames and 10 more revisiting the start."""
    wood = Texture(STRIPES, ((0.55, 0.36, 0.20), (0.66, 0.45, 0.26), (0.45, 0.28, 0.15)), 0.09, (1, 0, 0))
    prims: list = _shell(
        (4.0, 3.0, 2.6),
        floor=Texture(CHECKER, ((0.72, 0.66, 0.55), (0.35, 0.30, 0.26), (0.55, 0.20, 0.15)), 0.3),
        ceiling=Texture(NOISE, ((0.90, 0.90, 0.86), (0.75, 0.78, 0.80), (0.62, 0.66, 0.72)), 0.35),
        walls=[
            Texture(STRIPES, ((0.80, 0.74, 0.60), (0.60, 0.68, 0.72), (0.85, 0.84, 0.80)), 0.18, (0, 1, 0)),
            Texture(NOISE, ((0.70, 0.80, 0.70), (0.45, 0.60, 0.50), (0.85, 0.90, 0.75)), 0.25),
            Texture(CHECKER, ((0.85, 0.80, 0.72), (0.62, 0.52, 0.58), (0.30, 0.45, 0.60)), 0.4),
            Texture(STRIPES, ((0.78, 0.62, 0.50), (0.90, 0.82, 0.68), (0.55, 0.45, 0.40)), 0.25, (1, 0, 1)),
        ],
    )
    front = Texture(CHECKER, ((0.25, 0.35, 0.55), (0.40, 0.55, 0.70), (0.85, 0.80, 0.40)), 0.1)
    prims += [
        # Sideboard against the +y wall, two drawer fronts 2 cm proud, a ball and a vase on top.
        Box((0.3, 1.275, 0.4), (1.4, 0.45, 0.8), 0.0, wood, ("-z", "+y")),
        Box((-0.05, 1.04, 0.55), (0.6, 0.02, 0.3), 0.0, front, ("+y",)),
        Box((0.65, 1.04, 0.55), (0.6, 0.02, 0.3), 0.0, front, ("+y",)),
        Sphere((0.65, 1.3, 0.95), 0.15, Texture(NOISE, ((0.85, 0.25, 0.20), (0.95, 0.70, 0.25), (0.40, 0.10, 0.15)), 0.08)),
        Cylinder((-0.15, 1.3, 0.8), 0.08, 0.3, texture=Texture(STRIPES, ((0.20, 0.50, 0.45), (0.85, 0.85, 0.80), (0.15, 0.25, 0.40)), 0.05), caps=("top",)),
        # Bookcase against the -x wall with three shelf lips 3 cm proud.
        Box((-1.825, -0.4, 0.9), (0.35, 1.0, 1.8), 0.0,
            Texture(NOISE, ((0.50, 0.40, 0.30), (0.30, 0.45, 0.55), (0.75, 0.65, 0.45)), 0.12), ("-z", "-x")),
        *[Box((-1.635, -0.4, h), (0.03, 1.0, 0.04), 0.0, wood, ("-x",)) for h in (0.45, 0.9, 1.35)],
        # A 15 cm step in the (+x, -y) corner with a cube on it.
        Box((1.5, -1.1, 0.075), (1.0, 0.8, 0.15), 0.0,
            Texture(CHECKER, ((0.50, 0.50, 0.52), (0.70, 0.70, 0.68), (0.35, 0.40, 0.50)), 0.2), ("-z", "+x", "-y")),
        Box((1.55, -1.15, 0.35), (0.45, 0.45, 0.4), 0.0,
            Texture(STRIPES, ((0.80, 0.30, 0.35), (0.95, 0.75, 0.70), (0.45, 0.20, 0.30)), 0.07, (0, 0, 1)), ("-z",)),
        # A turned side table with a lamp: a cylinder stem ending inside a sphere shade.
        Box((-1.1, -1.0, 0.25), (0.5, 0.4, 0.5), 0.5,
            Texture(CHECKER, ((0.30, 0.25, 0.22), (0.55, 0.45, 0.35), (0.70, 0.60, 0.30)), 0.12), ("-z",)),
        Cylinder((-1.1, -1.0, 0.5), 0.03, 0.4, texture=Texture(STRIPES, ((0.75, 0.72, 0.65), (0.35, 0.33, 0.30), (0.60, 0.55, 0.40)), 0.04), caps=()),
        Sphere((-1.1, -1.0, 0.97), 0.12, Texture(NOISE, ((0.95, 0.90, 0.70), (0.85, 0.70, 0.45), (0.98, 0.95, 0.85)), 0.06)),
        # A round bin on the floor and a big ball.
        Cylinder((-1.3, 1.05, 0.0), 0.2, 0.6, texture=Texture(STRIPES, ((0.30, 0.55, 0.30), (0.70, 0.80, 0.45), (0.20, 0.35, 0.25)), 0.06, (0, 0, 1)), caps=("top",)),
        Sphere((1.25, 0.35, 0.25), 0.25, Texture(CHECKER, ((0.20, 0.40, 0.75), (0.90, 0.88, 0.80), (0.80, 0.30, 0.25)), 0.12)),
    ]
    canvas_a = Texture(NOISE, ((0.20, 0.45, 0.70), (0.85, 0.75, 0.35), (0.60, 0.20, 0.25)), 0.1)
    canvas_b = Texture(CHECKER, ((0.15, 0.20, 0.25), (0.90, 0.85, 0.70), (0.70, 0.35, 0.20)), 0.08)
    gilt = Texture(STRIPES, ((0.75, 0.60, 0.25), (0.55, 0.40, 0.15), (0.90, 0.80, 0.45)), 0.03, (1, 1, 1))
    prims += _picture_frame((2.0, 0.3, 1.5), (-1, 0, 0), 0.9, 0.65, gilt, canvas_a)
    prims += _picture_frame((-0.4, -1.5, 1.45), (0, 1, 0), 0.7, 0.9, gilt, canvas_b)
    return Scene("room", prims, OrbitTrajectory(center=(0.0, 0.0), radii=(1.1, 0.75), height=1.45, period=80, frames=90))


def studio() -> Scene:
    """A 6 x 4.5 x 3 m studio with more curved objects: a floor-to-ceiling pillar, a pipe along a wall,
    a sofa with a bolster, a drum stool, a ball on a pedestal, a low podium and a picture.
    100 frames: one lap of 90 frames and 10 more revisiting the start."""
    concrete = Texture(NOISE, ((0.62, 0.62, 0.60), (0.48, 0.49, 0.50), (0.75, 0.74, 0.70)), 0.2)
    prims: list = _shell(
        (6.0, 4.5, 3.0),
        floor=Texture(STRIPES, ((0.60, 0.45, 0.30), (0.70, 0.55, 0.38), (0.50, 0.36, 0.24)), 0.15, (1, 0, 0)),
        ceiling=Texture(CHECKER, ((0.92, 0.92, 0.90), (0.78, 0.80, 0.82), (0.60, 0.62, 0.66)), 0.5),
        walls=[
            concrete,
            Texture(CHECKER, ((0.82, 0.78, 0.70), (0.55, 0.62, 0.70), (0.40, 0.55, 0.45)), 0.45),
            Texture(STRIPES, ((0.85, 0.80, 0.65), (0.70, 0.55, 0.50), (0.90, 0.88, 0.82)), 0.3, (0, 0, 1)),
            Texture(NOISE, ((0.75, 0.85, 0.90), (0.50, 0.62, 0.75), (0.88, 0.86, 0.80)), 0.3),
        ],
    )
    fabric = Texture(CHECKER, ((0.25, 0.30, 0.45), (0.35, 0.42, 0.58), (0.70, 0.55, 0.30)), 0.08)
    prims += [
        # Pillar from floor to ceiling, no caps (they would lie inside the floor and ceiling).
        Cylinder((2.0, 1.5, 0.0), 0.25, 3.0, texture=concrete, caps=()),
        # Pipe along the +y wall under the ceiling, 5 cm off the wall.
        Cylinder((-2.8, 2.15, 2.75), 0.05, 5.6, (1, 0, 0),
                 Texture(STRIPES, ((0.70, 0.25, 0.20), (0.85, 0.80, 0.75), (0.50, 0.15, 0.12)), 0.2, (1, 0, 0))),
        # Sofa against the -y wall: seat, back, two arms, a bolster lying on the seat.
        Box((-0.5, -1.8, 0.21), (1.8, 0.9, 0.42), 0.0, fabric, ("-z", "-y")),
        Box((-0.5, -2.13, 0.63), (1.8, 0.24, 0.42), 0.0, fabric, ("-z", "-y")),
        Box((-1.55, -1.8, 0.33), (0.3, 0.9, 0.66), 0.0, fabric, ("-z", "-y")),
        Box((0.55, -1.8, 0.33), (0.3, 0.9, 0.66), 0.0, fabric, ("-z", "-y")),
        Cylinder((-1.4, -1.6, 0.53), 0.11, 1.8, (1, 0, 0),
                 Texture(STRIPES, ((0.80, 0.70, 0.40), (0.60, 0.30, 0.25), (0.90, 0.85, 0.70)), 0.05, (0, 0, 1))),
        # Drum stool and a ball on a pedestal.
        Cylinder((0.9, -0.9, 0.0), 0.3, 0.45, texture=Texture(NOISE, ((0.75, 0.45, 0.25), (0.90, 0.70, 0.40), (0.50, 0.25, 0.15)), 0.08), caps=("top",)),
        Cylinder((-2.3, 1.5, 0.0), 0.15, 1.0, texture=Texture(STRIPES, ((0.85, 0.85, 0.85), (0.60, 0.60, 0.62), (0.30, 0.30, 0.35)), 0.1, (0, 0, 1)), caps=("top",)),
        Sphere((-2.3, 1.5, 1.2), 0.2, Texture(CHECKER, ((0.85, 0.20, 0.25), (0.95, 0.90, 0.85), (0.20, 0.30, 0.60)), 0.1)),
        Sphere((2.2, -1.5, 0.35), 0.35, Texture(NOISE, ((0.25, 0.60, 0.40), (0.80, 0.85, 0.45), (0.15, 0.35, 0.30)), 0.12)),
        # A 20 cm podium in the (-x, +y) quarter carrying a cube, and a shelf of boxes on the +x wall.
        Box((-1.2, 1.4, 0.1), (1.4, 1.0, 0.2), 0.3, Texture(CHECKER, ((0.45, 0.45, 0.48), (0.65, 0.62, 0.58), (0.30, 0.35, 0.45)), 0.25), ("-z",)),
        Box((-1.0, 1.45, 0.45), (0.5, 0.5, 0.5), -0.2, Texture(STRIPES, ((0.30, 0.50, 0.75), (0.80, 0.85, 0.90), (0.20, 0.30, 0.45)), 0.08, (1, 1, 0)), ("-z",)),
        Box((2.8, 0.0, 0.45), (0.4, 1.6, 0.9), 0.0, Texture(NOISE, ((0.55, 0.40, 0.30), (0.70, 0.55, 0.35), (0.40, 0.30, 0.25)), 0.1), ("-z", "+x")),
        *[Box((2.585, 0.0, h), (0.03, 1.6, 0.04), 0.0, concrete, ("+x",)) for h in (0.3, 0.6)],
    ]
    prims += _picture_frame((-3.0, -0.5, 1.6), (1, 0, 0), 1.2, 0.8,
                            Texture(STRIPES, ((0.15, 0.15, 0.15), (0.35, 0.35, 0.35), (0.55, 0.50, 0.40)), 0.03, (0, 1, 1)),
                            Texture(NOISE, ((0.90, 0.55, 0.20), (0.20, 0.45, 0.65), (0.95, 0.90, 0.80)), 0.12))
    return Scene("studio", prims, OrbitTrajectory(center=(0.0, 0.0), radii=(1.8, 1.15), height=1.5, period=90, frames=100))


# name -> builder of each procedural scene; scene files scenes/<name>.yaml ship beside this module.
SCENES = {"room": room, "studio": studio}


@functools.cache
def fixed_scene(name: str) -> Scene:
    """The scene SCENES[name] builds, built once per process and shared (treat it as read-only)."""
    return SCENES[name]()
