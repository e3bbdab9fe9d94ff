"""A family of procedural rooms, one per seed: `random_room(seed)`, the `random` synthetic scene.

Each seed draws a box room of 2-10 m per side and 2.3-3.5 m high, 2-8 objects built from the primitives of
`room` and `studio` (boxes, cylinders, spheres, shelves with proud lips, sphere-swept statues on pedestals,
framed pictures), textures taken from those two scenes at random scales, and a camera path at 0.8-2 m
height: an orbit looking inwards across a small room, an orbit looking outwards at the near walls, or a
walk along the walls looking ahead, where the walls are seen at grazing angles. Every path keeps the walls
it looks at about 1-6 m away and the camera at least CLEARANCE from every surface. The same seed builds
the same scene everywhere (NumPy's PCG64 stream of the seed); world frame as in warpgs.scenes.rooms.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .primitives import Box, Cylinder, Sphere, Texture
from .rooms import _picture_frame, _shell, fixed_scene
from .scene import Scene
from .trajectory import OrbitTrajectory

__all__ = ["random_room", "RandomRoom", "ROOM_SIDES", "ROOM_HEIGHTS", "OBJECT_COUNTS", "EYE_HEIGHTS", "CLEARANCE", "VIEWS"]

ROOM_SIDES = (2.0, 10.0)  # metres, each horizontal side
ROOM_HEIGHTS = (2.3, 3.5)
OBJECT_COUNTS = (2, 8)
EYE_HEIGHTS = (0.8, 2.0)  # metres, the camera's lowest and highest point
CLEARANCE = 0.4  # metres from the camera to the nearest surface, anywhere on the path
VIEWS = ("inward", "outward", "along")
TEXTURE_SCALES = (0.5, 2.0)  # each texture's pattern size is the source scene's times a factor in this range
# Frames per lap: enough that the camera moves about STEP per frame, within PERIODS (the built-in room laps
# in 80); a long walk in a big room moves further per frame, as its walls are further away.
STEP = 0.12
PERIODS = (80, 120)

_HEIGHT_SWING = 0.1  # OrbitTrajectory's default bob


@dataclasses.dataclass
class RandomRoom(Scene):
    """A Scene with what its seed drew: the view of its path (one of VIEWS) and the kind of each object placed
    (the builder's name: box, cylinder, sphere, statue, shelf, picture)."""

    seed: int = 0
    view: str = ""
    objects: tuple[str, ...] = ()


def _palette() -> list[Texture]:
    """The textures of the built-in room and studio, each once, in a fixed order."""
    textures = [p.texture for name in ("room", "studio") for p in fixed_scene(name).primitives]
    return list(dict.fromkeys(textures))


def _texture(rng: np.random.Generator, palette: list[Texture]) -> Texture:
    tex = palette[rng.integers(len(palette))]
    return dataclasses.replace(tex, scale=tex.scale * math.exp(rng.uniform(*np.log(TEXTURE_SCALES))))


def _trajectory(rng: np.random.Generator, half: np.ndarray, ceiling: float,
                view: str | None) -> tuple[str, OrbitTrajectory]:
    """A lap around the room's centre for the room of half extents `half` (x, y) and `ceiling` height.

    inward: an ellipse at a quarter to a half of the half extents looking across the room (rooms up to
    7 m per side, so the far wall stays within about 6 m); outward: an ellipse near the centre looking at
    the nearer walls (any room); along: a walk 0.8-1.3 m from the walls looking
    ahead and slightly inwards, the walls ahead at grazing angles (rooms of 2.4-8 m per side)."""
    allowed = [v for v, ok in zip(VIEWS, (half.max() <= 3.5, True, 1.2 <= half.min() and half.max() <= 4.0)) if ok]
    if view is None:
        view = allowed[rng.integers(len(allowed))]
    elif view not in allowed:
        raise ValueError(f"view {view!r} does not fit a room of {2 * half[0]:.1f} x {2 * half[1]:.1f} m; "
                         f"this one allows {', '.join(allowed)}")
    if view == "inward":
        radii = half * rng.uniform(0.25, 0.5)
        yaw_offset = math.pi
    elif view == "outward":
        radii = np.maximum(half - 1.0, 0.25) * rng.uniform(0.2, 0.6)
        yaw_offset = 0.0
    else:
        radii = half - rng.uniform(0.8, 1.3)
        yaw_offset = math.pi / 2 + rng.uniform(0.2, 0.5)
    radii = np.minimum(radii, half - CLEARANCE - 0.2)  # the walls stay clear of the camera, with a margin
    a, b = radii
    perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan's approximation
    period = int(np.clip(math.ceil(perimeter / STEP), *PERIODS))
    top = min(EYE_HEIGHTS[1], ceiling - CLEARANCE) - _HEIGHT_SWING
    height = rng.uniform(EYE_HEIGHTS[0] + _HEIGHT_SWING, top)
    return view, OrbitTrajectory(center=(0.0, 0.0), radii=(float(a), float(b)), height=float(height), period=period,
                           frames=period + 10, height_swing=_HEIGHT_SWING, yaw_offset=float(yaw_offset),
                           pitch_mean=float(rng.uniform(-0.3, -0.1)))


# Object builders: each returns (primitives, footprint radius about `at` in metres). Sizes in metres.

def _box(rng, at, palette, ceiling):
    size = (rng.uniform(0.25, 1.0), rng.uniform(0.25, 1.0), rng.uniform(0.2, 1.2))
    box = Box((at[0], at[1], size[2] / 2), size, rng.uniform(0, math.pi), _texture(rng, palette), ("-z",))
    return [box], math.hypot(size[0], size[1]) / 2


def _cylinder(rng, at, palette, ceiling):
    radius, height = rng.uniform(0.1, 0.4), rng.uniform(0.3, 1.2)
    return [Cylinder((at[0], at[1], 0.0), radius, height, texture=_texture(rng, palette), caps=("top",))], radius


def _sphere(rng, at, palette, ceiling):
    radius = rng.uniform(0.15, 0.5)
    return [Sphere((at[0], at[1], radius), radius, _texture(rng, palette))], radius


def _statue(rng, at, palette, ceiling):
    """A pedestal carrying a chain of 4-6 overlapping spheres shrinking along a rising, bending curve."""
    pedestal_r, pedestal_h = rng.uniform(0.15, 0.25), rng.uniform(0.4, 0.9)
    prims: list = [Cylinder((at[0], at[1], 0.0), pedestal_r, pedestal_h, texture=_texture(rng, palette),
                            caps=("top",))]
    skin = _texture(rng, palette)
    count = int(rng.integers(4, 7))
    radii = np.linspace(rng.uniform(0.13, 0.18), rng.uniform(0.06, 0.09), count)
    heading, lean = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 0.9)
    centre = np.array([at[0], at[1], pedestal_h + 0.6 * radii[0]])
    reach = 0.0
    for k, r in enumerate(radii):
        prims.append(Sphere(tuple(centre), float(r), skin))
        reach = max(reach, math.hypot(centre[0] - at[0], centre[1] - at[1]) + r)
        if k + 1 < count:  # the next centre overlaps this sphere: a step of 0.6 of the two radii
            step = 0.6 * (r + radii[k + 1])
            turn = heading + 1.2 * k
            centre = centre + step * np.array([math.sin(lean) * math.cos(turn), math.sin(lean) * math.sin(turn),
                                               math.cos(lean)])
    return prims, max(reach, pedestal_r)


def _shelf(rng, wall, palette, ceiling):
    """A bookcase against a wall with 2-4 shelf lips 3 cm proud of its front."""
    point, inward, _ = wall
    depth, width = rng.uniform(0.25, 0.4), rng.uniform(0.6, 1.4)
    height = rng.uniform(1.0, min(2.0, ceiling - 0.3))
    yaw = math.atan2(inward[1], inward[0])  # the box's +x points into the room, its -x face is on the wall
    centre = point + inward * depth / 2
    prims: list = [Box((centre[0], centre[1], height / 2), (depth, width, height), yaw, _texture(rng, palette),
                       ("-z", "-x"))]
    lip = _texture(rng, palette)
    front = point + inward * (depth + 0.015)
    for h in np.linspace(0, height, int(rng.integers(2, 5)) + 2)[1:-1]:
        prims.append(Box((front[0], front[1], float(h)), (0.03, width, 0.04), yaw, lip, ("-x",)))
    return prims, math.hypot(depth + 0.03, width / 2)


def _picture(rng, wall, palette, ceiling):
    point, inward, _ = wall
    width, height = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.9)
    centre = (point[0], point[1], rng.uniform(1.1, min(1.8, ceiling - 0.3 - height / 2)))
    return _picture_frame(centre, inward, width, height, _texture(rng, palette), _texture(rng, palette)), width / 2


FLOOR_OBJECTS = (_box, _cylinder, _sphere, _statue)
WALL_OBJECTS = (_shelf, _picture)


def _wall_spot(rng, half: np.ndarray, margin: float):
    """(point on a wall at floor level, the wall's inward normal, along-wall unit vector) of a random wall."""
    k = int(rng.integers(4))
    axis, sign = k // 2, (-1.0, 1.0)[k % 2]  # walls at -x, +x, -y, +y
    other = 1 - axis
    point = np.zeros(3)
    point[axis] = sign * half[axis]
    point[other] = rng.uniform(-1, 1) * max(half[other] - margin, 0.0)
    inward, along = np.zeros(3), np.zeros(3)
    inward[axis], along[other] = -sign, 1.0
    return point, inward, along


def _clear_of(prims, eyes: np.ndarray) -> bool:
    return min(float(p.distance(eyes).min()) for p in prims) >= CLEARANCE


def random_room(seed: int, *, size: tuple[float, float, float] | None = None, objects: int | None = None,
                view: str | None = None) -> RandomRoom:
    """The procedural room of `seed` (an integer >= 0). size (x, y, z metres), objects (the count) and view
    (inward, outward, along: see _trajectory) replace what the seed would draw; the rest is still drawn."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"random_room needs an integer seed >= 0, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    palette = _palette()
    drawn = (rng.uniform(*ROOM_SIDES), rng.uniform(*ROOM_SIDES), rng.uniform(*ROOM_HEIGHTS))
    sx, sy, sz = size if size is not None else drawn
    half = np.array([sx, sy]) / 2
    prims: list = _shell((sx, sy, sz), _texture(rng, palette), _texture(rng, palette),
                         [_texture(rng, palette) for _ in range(4)])
    view, trajectory = _trajectory(rng, half, sz, view)
    eyes = trajectory.poses(trajectory.period)[:, :3, 3]
    count = int(rng.integers(OBJECT_COUNTS[0], OBJECT_COUNTS[1] + 1)) if objects is None else objects
    footprints: list[tuple[np.ndarray, float]] = []  # (centre xy, radius) of each placed object
    kinds: list[str] = []
    for _ in range(count):
        builders = FLOOR_OBJECTS + WALL_OBJECTS
        build = builders[rng.integers(len(builders))]
        # Try spots until the object stays clear of the camera, the walls and the other objects; objects
        # that do not fit shrink (a small room's free band is narrow) by drawing again.
        for _attempt in range(200):
            if build in WALL_OBJECTS:
                wall = _wall_spot(rng, half, 0.8)
                parts, radius = build(rng, wall, palette, sz)
                at = wall[0][:2]
                inside = True
            else:
                at = rng.uniform(-1, 1, 2) * np.maximum(half - 0.3, 0.0)
                parts, radius = build(rng, at, palette, sz)
                inside = bool(np.all(np.abs(at) + radius <= half - 0.05))
            apart = all(np.linalg.norm(at - c) >= radius + r + 0.1 for c, r in footprints)
            if inside and apart and _clear_of(parts, eyes):
                prims += parts
                footprints.append((at, radius))
                kinds.append(build.__name__.lstrip("_"))
                break
    return RandomRoom(f"random_{seed}", prims, trajectory, seed=int(seed), view=view, objects=tuple(kinds))
