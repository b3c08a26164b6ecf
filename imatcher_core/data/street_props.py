"""Procedural streets: the layout of :func:`procedural_street` and its props.

A street is the inside of a long box (a :class:`~.scene_geometry.Room` along x: the ground, its long walls the
far facades behind the buildings, its ends and its 40 m ceiling out of the LiDAR's reach) furnished with
boxes, vertical cylinders and spheres: a road between raised sidewalks; building blocks along both sides
(boxes of varied length, depth and height with gaps between them, some with a shop awning, some gaps closed
by a wall or fence), half of them with articulated facades (floor bands and pilasters standing out of a
recessed wall: rows of window openings) or balconies; cars parked along both kerbs (a body and a cabin, or
a van); lamp posts, sign posts, trees (a trunk and a crown of spheres), bollards, benches, bins and bus
shelters on the sidewalks.

Determinism: every draw is a float64 (or bounded integer) draw of the caller's generator and the
trigonometry is on scalars, so a seed gives the same street on every machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scene_geometry import Room, SceneBox, SceneCylinder, SceneSphere

__all__ = ["STREET_HEIGHT", "Street", "procedural_street"]

STREET_HEIGHT = 40.0
"""Height of the street's box, metres: its ceiling is far beyond the upward beams' reach."""


@dataclass
class Street:
    """A procedural street: its solids and the layout a drive needs.

    Attributes:
        room: the street's box (x along the street) and its solids.
        centre: y of the road's centre line, metres.
        road_half: half the road's width (kerb to kerb), metres.
    """

    room: Room
    centre: float
    road_half: float


# --- the street -----------------------------------------------------------------------------------------


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, yaw: float = 0.0) -> SceneBox:
    """The box spanning ``[x0, x1] x [y0, y1] x [z0, z1]`` (corners in any order), turned by ``yaw``."""
    return SceneBox(((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), (abs(x1 - x0) / 2, abs(y1 - y0) / 2,
                    abs(z1 - z0) / 2), yaw)  # fmt: skip


def _buildings(rng: np.random.Generator, length: float, front: float, back: float) -> list[SceneBox]:
    """The blocks of one side: facades at ``y = front`` (plus a setback), reaching at most to ``y = back``.

    Blocks are 8-30 m long, 4-14 m deep and 5-25 m high; gaps of 0.5-2 m (30 %) or 3-15 m between them, a
    wide gap closed by a wall or fence (1-2.5 m high) 40 % of the time; 30 % of the blocks have an awning
    over the sidewalk; facades as :func:`_facade`.
    """
    side = 1.0 if back > front else -1.0
    boxes = []
    x = float(rng.uniform(0.0, 10.0))
    while x < length:
        size, setback = float(rng.uniform(8.0, 30.0)), float(rng.uniform(0.0, 2.0))
        depth = min(float(rng.uniform(4.0, 14.0)), abs(back - front) - setback)
        height = float(rng.uniform(5.0, 25.0))
        face = front + side * setback
        x1 = min(x + size, length)
        boxes.append(_box(x, x1, face, face + side * depth, 0.0, height))
        boxes += _facade(rng, x, x1, face, -side, height)
        if rng.uniform() < 0.3 and x1 - x > 3.0:  # an awning over the sidewalk
            reach, z = float(rng.uniform(0.6, 1.2)), float(rng.uniform(2.6, 3.2))
            boxes.append(_box(x + 1.0, x1 - 1.0, face, face - side * (setback + reach), z, z + 0.25))
        gap = float(rng.uniform(0.5, 2.0)) if rng.uniform() < 0.3 else float(rng.uniform(3.0, 15.0))
        if gap >= 3.0 and rng.uniform() < 0.4:  # a wall or fence across the gap
            boxes.append(_box(x1, x1 + gap, front, front + side * 0.2, 0.0, float(rng.uniform(1.0, 2.5))))
        x = x1 + gap
    return boxes


def _facade(rng: np.random.Generator, x0: float, x1: float, face: float, out: float, height: float) -> list[SceneBox]:
    """What stands out of the facade at ``y = face`` (towards ``out``, +-1) of a block from ``x0`` to ``x1``.

    40 %: a grid of floor bands (every 2.8-3.6 m) and pilasters (every 2.5-5 m) 0.25-0.45 m deep: the wall
    between them reads as rows of recessed windows; 25 %: balconies (slabs with a parapet) on the upper
    floors; otherwise a plain wall.
    """
    kind, boxes = float(rng.uniform()), []
    if x1 - x0 < 4.0 or height < 6.0:
        return boxes
    floor, depth = float(rng.uniform(2.8, 3.6)), float(rng.uniform(0.25, 0.45))
    if kind < 0.4:
        z = floor
        while z < height - 0.5:
            boxes.append(_box(x0, x1, face, face + out * depth, z - 0.15, z + 0.15))
            z += floor
        x, step = x0, float(rng.uniform(2.5, 5.0))
        while x <= x1 + 1e-9:
            boxes.append(_box(max(x - 0.25, x0), min(x + 0.25, x1), face, face + out * depth, 0.0, height))
            x += step
    elif kind < 0.65:
        z, width = floor, float(rng.uniform(1.5, 3.0))
        while z < height - 1.5:
            x = x0 + float(rng.uniform(0.5, 2.0))
            while x + width < x1 - 0.5:
                reach = float(rng.uniform(0.8, 1.4))
                boxes.append(_box(x, x + width, face, face + out * reach, z - 0.1, z + 0.1))
                boxes.append(_box(x, x + width, face + out * (reach - 0.08), face + out * reach, z + 0.1, z + 1.0))
                x += width + float(rng.uniform(1.0, 3.0))
            z += floor
    return boxes


def _parked_cars(rng: np.random.Generator, length: float, kerb: float, side: float) -> list[SceneBox]:
    """Cars parked along the kerb at ``y = kerb`` (the road on the ``-side`` of it): about half the spaces taken.

    A car is a body (3.8-4.8 m long, 0.3-1.0 m above the ground) and a cabin above it (up to 1.6 m); one
    in six is a van (one box from 0.3 m up to 2.1-2.5 m). Yaw within 3 degrees of the street's.
    """
    boxes = []
    x = float(rng.uniform(0.0, 8.0))
    while x < length:
        if rng.uniform() < 0.5:
            x += float(rng.uniform(4.0, 12.0))
            continue
        half_len = float(rng.uniform(1.9, 2.4))
        y = kerb - side * (0.3 + 0.9)
        yaw = math.radians(float(rng.uniform(-3.0, 3.0)))
        if rng.uniform() < 1.0 / 6.0:
            hz = float(rng.uniform(0.9, 1.1))
            boxes.append(SceneBox((x + half_len, y, 0.3 + hz), (half_len + 0.3, 0.95, hz), yaw))
        else:
            boxes.append(SceneBox((x + half_len, y, 0.65), (half_len, 0.9, 0.35), yaw))
            shift = float(rng.uniform(-0.4, 0.1))
            c, s = math.cos(yaw), math.sin(yaw)
            boxes.append(SceneBox((x + half_len + c * shift, y + s * shift, 1.3), (1.1, 0.8, 0.3), yaw))
        x += 2.0 * half_len + float(rng.uniform(0.5, 2.0))
    return boxes


def _sidewalk_props(rng: np.random.Generator, length: float, kerb: float, side: float, sidewalk: float,
                    room: Room) -> None:  # fmt: skip
    """Posts, trees and street furniture on one sidewalk (``side`` +-1 away from the road), into ``room``.

    Lamp posts every 15-35 m, 0.5 m behind the kerb (5-9 m, 8-15 cm in radius), some with a sign plate; on
    60 % of the sides trees every 8-20 m (a trunk of 15-30 cm, 2.5-4 m, and a crown of one to three spheres
    of 1-2.2 m); every 10-40 m one of: a row of bollards, a bench, a bin, a bus shelter (a roof on posts and
    a back panel).
    """
    x = float(rng.uniform(0.0, 20.0))
    while x < length:
        y, top = kerb + side * 0.5, float(rng.uniform(5.0, 9.0))
        room.cylinders.append(SceneCylinder(x, y, float(rng.uniform(0.08, 0.15)), 0.0, top))
        if rng.uniform() < 0.3:  # a sign plate
            z = float(rng.uniform(2.2, 3.0))
            room.boxes.append(_box(x - 0.35, x + 0.35, y - 0.03, y + 0.03, z, z + float(rng.uniform(0.5, 0.8))))
        x += float(rng.uniform(15.0, 35.0))
    if rng.uniform() < 0.6:
        x = float(rng.uniform(0.0, 10.0))
        while x < length:
            y, top = kerb + side * float(rng.uniform(1.0, max(sidewalk - 0.8, 1.0))), float(rng.uniform(2.5, 4.0))
            room.cylinders.append(SceneCylinder(x, y, float(rng.uniform(0.15, 0.3)), 0.0, top))
            for _ in range(int(rng.integers(1, 4))):
                r = float(rng.uniform(1.0, 2.2))
                room.spheres.append(SceneSphere((x + float(rng.uniform(-0.8, 0.8)), y + float(rng.uniform(-0.5, 0.5)),
                                                 top + r * float(rng.uniform(0.5, 0.9))), r))  # fmt: skip
            x += float(rng.uniform(8.0, 20.0))
    x = float(rng.uniform(0.0, 15.0))
    while x < length:
        y, kind = kerb + side * float(rng.uniform(0.8, max(sidewalk - 0.6, 0.8))), int(rng.integers(0, 4))
        if kind == 0:  # bollards
            for k in range(int(rng.integers(3, 7))):
                room.cylinders.append(SceneCylinder(x + 1.5 * k, kerb + side * 0.4, 0.1, 0.0, 1.0))
        elif kind == 1:  # a bench: a seat and a back
            room.boxes.append(_box(x, x + 1.8, y - 0.25, y + 0.25, 0.4, 0.5))
            room.boxes.append(_box(x, x + 1.8, y + side * 0.2, y + side * 0.3, 0.5, 0.95))
        elif kind == 2:  # a bin
            room.cylinders.append(SceneCylinder(x, y, 0.3, 0.0, 1.0))
        else:  # a bus shelter
            back = kerb + side * min(sidewalk - 0.3, 2.2)
            for px in (x, x + 4.0):
                room.cylinders.append(SceneCylinder(px, back, 0.06, 0.0, 2.5))
            room.boxes.append(_box(x - 0.3, x + 4.3, kerb + side * 0.6, back + side * 0.1, 2.5, 2.65))
            room.boxes.append(_box(x, x + 4.0, back - 0.03, back + 0.03, 0.3, 2.3))
        x += float(rng.uniform(10.0, 40.0))


def procedural_street(rng: np.random.Generator, length: float) -> Street:
    """A furnished street drawn from ``rng`` (float64 draws only).

    The box is ``length`` long, 40-60 m wide and :data:`STREET_HEIGHT` high; the road 12-16 m wide, centred,
    with 2.5-4 m sidewalks (15 cm high) up to the box's long walls; buildings behind the sidewalks, cars
    parked in the road's outer 2 m, posts, trees and furniture on the sidewalks. The road's inner 7.4 m or more (between
    the parked cars) is kept free, so a LiDAR driven there is never inside a solid.

    Args:
        rng: the generator.
        length: the street's length along x, metres.

    Returns:
        The street.
    """
    width = float(rng.uniform(40.0, 60.0))
    centre, road_half, sidewalk = width / 2, float(rng.uniform(6.0, 8.0)), float(rng.uniform(2.5, 4.0))
    room = Room((length, width, STREET_HEIGHT))
    for side in (-1.0, 1.0):
        kerb = centre + side * road_half
        wall = 0.0 if side < 0 else width
        room.boxes.append(_box(0.0, length, kerb, wall, 0.0, 0.15))  # the sidewalk (and the ground behind)
        room.boxes += _buildings(rng, length, kerb + side * sidewalk, wall - side * 0.5)
        room.boxes += _parked_cars(rng, length, kerb, side)
        _sidewalk_props(rng, length, kerb, side, sidewalk, room)
    return Street(room, centre, road_half)


