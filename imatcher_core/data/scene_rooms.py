"""Procedural cluttered rooms: the layout of :func:`procedural_room` and its furniture-like props.

A room is an axis-aligned box (floor, four walls, ceiling) full of distinct objects of varied size and
curvature, built from :class:`~.scene_geometry.SceneBox`, :class:`~.scene_geometry.SceneCylinder` and
:class:`~.scene_geometry.SceneSphere` solids. Along the walls: shelves holding books, jars and balls,
cabinets with a monitor or a vase on top, sofas with cushions, radiators (rows of thin fins), potted plants
(a pot and a crown of spheres), floor lamps (a thin pole and a shade), bins. In the room: tables set with
cups, bottles, bowls and books, with chairs around them, stools, stacked boxes and balls on the floor. On
the walls and the ceiling: door and window frames, pictures and boards, pipes in the corners, beams and
hanging lamps. The middle of the room (1 m from every wall, 1.2-1.9 m high) stays free, so the cameras
placed there are never inside an object.

Determinism: every draw is a float64 (or bounded integer) draw of the caller's generator and the
trigonometry is on scalars, so a seed gives the same room on every machine.
"""

from __future__ import annotations

import math

import numpy as np

from .scene_geometry import Room, SceneBox, SceneCylinder, SceneSphere

__all__ = ["procedural_room"]


class _Builder:
    """Adds solids to a room; ``taken`` are the footprint circles ``(x, y, r)`` of the placed objects."""

    def __init__(self, room: Room, rng: np.random.Generator) -> None:
        self.room, self.rng = room, rng
        self.taken: list[tuple[float, float, float]] = []

    def u(self, lo: float, hi: float) -> float:
        """One uniform draw in ``[lo, hi)``."""
        return float(self.rng.uniform(lo, hi))

    def free(self, x: float, y: float, r: float) -> bool:
        """Whether the circle ``(x, y, r)`` misses every placed footprint."""
        return all((x - a) ** 2 + (y - b) ** 2 > (r + q) ** 2 for a, b, q in self.taken)

    def spot(self, r: float, margin: float, tries: int = 20) -> tuple[float, float] | None:
        """A free footprint of radius ``r`` at least ``margin`` from the walls (taken), or None."""
        width, depth, _ = self.room.size
        for _ in range(tries):
            x, y = self.u(margin, width - margin), self.u(margin, depth - margin)
            if self.free(x, y, r):
                self.taken.append((x, y, r))
                return x, y
        return None

    def wall_spot(self, r: float, offset: float) -> tuple[float, float, float] | None:
        """A free footprint ``offset`` from a random wall: ``(x, y, yaw)``, the object's back (+y) to the wall."""
        width, depth, _ = self.room.size
        wall = int(self.rng.integers(0, 4))  # x = 0, x = width, y = 0, y = depth
        along = width if wall in (2, 3) else depth
        if along < 2 * r + 0.2:
            return None
        t = self.u(r + 0.1, along - r - 0.1)
        x, y = {0: (offset, t), 1: (width - offset, t), 2: (t, offset), 3: (t, depth - offset)}[wall]
        if not self.free(x, y, r):
            return None
        self.taken.append((x, y, r))
        return x, y, {0: math.pi / 2, 1: -math.pi / 2, 2: math.pi, 3: 0.0}[wall]

    def box(self, x: float, y: float, z: float, half: tuple[float, float, float], yaw: float = 0.0) -> None:
        """A box centred at ``(x, y, z)``."""
        self.room.boxes.append(SceneBox((x, y, z), half, yaw))

    def cyl(self, x: float, y: float, r: float, z0: float, z1: float) -> None:
        """A vertical cylinder from ``z0`` to ``z1``."""
        self.room.cylinders.append(SceneCylinder(x, y, r, z0, z1))

    def ball(self, x: float, y: float, z: float, r: float) -> None:
        """A sphere."""
        self.room.spheres.append(SceneSphere((x, y, z), r))


def _frame(x: float, y: float, yaw: float):
    """``at(dx, dy) -> (x, y)``: a local offset of an object at ``(x, y)`` turned by ``yaw``, in the room."""
    c, s = math.cos(yaw), math.sin(yaw)
    return lambda dx, dy: (x + c * dx - s * dy, y + s * dx + c * dy)


# --- props ----------------------------------------------------------------------------------------------


def _small_items(b: _Builder, x: float, y: float, hw: float, hd: float, z: float, count: int) -> None:
    """``count`` small objects on the surface ``[x +- hw] x [y +- hd]`` at height ``z``: cups, bottles, bowls, books."""
    for _ in range(count):
        px, py = b.u(x - hw + 0.08, x + hw - 0.08), b.u(y - hd + 0.08, y + hd - 0.08)
        kind = int(b.rng.integers(0, 4))
        if kind == 0:  # a cup
            b.cyl(px, py, b.u(0.035, 0.05), z, z + b.u(0.08, 0.12))
        elif kind == 1:  # a bottle: a body, a neck and a cap
            r, h = b.u(0.03, 0.045), b.u(0.15, 0.25)
            b.cyl(px, py, r, z, z + h)
            b.cyl(px, py, 0.4 * r, z + h, z + h + 0.06)
        elif kind == 2:  # a bowl or a fruit
            r = b.u(0.04, 0.09)
            b.ball(px, py, z + r, r)
        else:  # a pile of books
            for k in range(int(b.rng.integers(1, 4))):
                b.box(px, py, z + 0.02 + 0.04 * k, (b.u(0.08, 0.13), b.u(0.1, 0.15), 0.018), b.u(-0.5, 0.5))


def _shelf(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A frame of boards (its back at local +y) holding books, jars and balls."""
    at = _frame(x, y, yaw)
    hw, hd, height = b.u(0.4, 0.6), 0.17, b.u(1.2, 1.8)
    b.box(*at(0, hd - 0.01), height / 2, (hw, 0.01, height / 2), yaw)
    for sx in (-1, 1):
        b.box(*at(sx * (hw - 0.01), 0), height / 2, (0.01, hd, height / 2), yaw)
    boards = int(b.rng.integers(3, 6))
    step = (height - 0.04) / (boards - 1)
    for k in range(boards):
        b.box(*at(0, 0), 0.02 + k * step, (hw, hd, 0.015), yaw)
    for k in range(boards - 1):
        z, off = 0.035 + k * step, -hw + 0.05
        while off < hw - 0.1:
            kind, w = int(b.rng.integers(0, 4)), b.u(0.04, 0.14)
            if kind == 0 and off + 2 * w < hw:  # a block of books
                h = min(b.u(0.1, 0.25), step - 0.05)
                b.box(*at(off + w, 0.02), z + h / 2, (w, 0.12, h / 2), yaw)
            elif kind == 1:  # a jar
                b.cyl(*at(off + 0.05, 0.0), 0.045, z, z + min(b.u(0.08, 0.2), step - 0.05))
            elif kind == 2:  # a ball
                r = min(0.06, (step - 0.05) / 2)
                b.ball(*at(off + 0.06, 0.0), z + r, r)
            off += 2 * w + b.u(0.03, 0.2)


def _cabinet(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A cabinet (back at local +y) with a monitor on a stand or a vase on top."""
    at = _frame(x, y, yaw)
    hw, hd, h = b.u(0.3, 0.55), 0.22, b.u(0.6, 0.9)
    b.box(*at(0, 0), h / 2, (hw, hd, h / 2), yaw)
    b.box(*at(0, -hd - 0.01), h * 0.75, (hw * 0.8, 0.01, 0.015), yaw)  # a handle bar
    if b.rng.uniform() < 0.6:
        mw, mh = b.u(0.2, 0.32), b.u(0.13, 0.2)
        b.cyl(*at(0, 0.05), 0.025, h, h + 0.12)
        b.box(*at(0, 0.05), h + 0.12 + mh, (mw, 0.015, mh), yaw)
    else:
        r = b.u(0.06, 0.1)
        b.cyl(*at(b.u(-hw + 0.1, hw - 0.1), 0), r, h, h + b.u(0.15, 0.3))
    _small_items(b, *at(0, 0), hw * 0.6, 0.12, h, int(b.rng.integers(0, 3)))


def _sofa(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A seat, a back (at local +y), two arms and a few cushions."""
    at = _frame(x, y, yaw)
    hw = b.u(0.7, 1.1)
    b.box(*at(0, -0.05), 0.22, (hw, 0.4, 0.22), yaw)
    b.box(*at(0, 0.35), 0.5, (hw, 0.1, 0.35), yaw)
    for sx in (-1, 1):
        b.box(*at(sx * (hw + 0.08), -0.05), 0.32, (0.08, 0.45, 0.32), yaw)
    for _ in range(int(b.rng.integers(1, 4))):
        b.box(*at(b.u(-hw + 0.25, hw - 0.25), 0.15), 0.6, (0.2, 0.08, 0.18), yaw + b.u(-0.3, 0.3))


def _radiator(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A row of thin vertical fins between two pipes, against the wall."""
    at = _frame(x, y, yaw)
    fins, z0, h = int(b.rng.integers(6, 14)), b.u(0.12, 0.2), b.u(0.4, 0.6)
    half = 0.03 * fins
    for k in range(fins):
        b.box(*at(-half + 0.03 + 0.06 * k, -0.05), z0 + h / 2, (0.012, 0.04, h / 2), yaw)
    for z in (z0 + 0.04, z0 + h - 0.04):
        b.box(*at(0, -0.05), z, (half + 0.03, 0.02, 0.02), yaw)


def _plant(b: _Builder, x: float, y: float) -> None:
    """A pot and a crown of two to four spheres."""
    r, h = b.u(0.12, 0.2), b.u(0.25, 0.45)
    b.cyl(x, y, r, 0.0, h)
    b.cyl(x, y, r * 0.9, h, h + 0.04)
    for _ in range(int(b.rng.integers(2, 5))):
        s = b.u(0.12, 0.25)
        b.ball(x + b.u(-0.12, 0.12), y + b.u(-0.12, 0.12), h + s + b.u(0.0, 0.35), s)


def _floor_lamp(b: _Builder, x: float, y: float) -> None:
    """A disc base, a thin pole and a shade (a cylinder or a sphere)."""
    top = b.u(1.3, 1.7)
    b.cyl(x, y, b.u(0.12, 0.18), 0.0, 0.03)
    b.cyl(x, y, 0.015, 0.03, top)
    if b.rng.uniform() < 0.5:
        b.cyl(x, y, b.u(0.15, 0.22), top, top + b.u(0.2, 0.3))
    else:
        b.ball(x, y, top + 0.12, b.u(0.12, 0.18))


def _table(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A table top on four legs, set with small objects, and one to four chairs around it."""
    at = _frame(x, y, yaw)
    hw, hd, top = b.u(0.4, 0.8), b.u(0.3, 0.45), b.u(0.70, 0.78)
    b.box(*at(0, 0), top, (hw, hd, 0.02), yaw)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(*at(sx * (hw - 0.05), sy * (hd - 0.05)), (top - 0.02) / 2, (0.025, 0.025, (top - 0.02) / 2), yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = hw * abs(c) + hd * abs(s), hw * abs(s) + hd * abs(c)  # the top's footprint, axis-aligned
    _small_items(b, x, y, ex * 0.7, ey * 0.7, top + 0.02, int(b.rng.integers(2, 6)))
    sides = [(0.0, -hd - 0.3, math.pi / 2), (0.0, hd + 0.3, -math.pi / 2), (-hw - 0.3, 0.0, 0.0),
             (hw + 0.3, 0.0, math.pi)]  # fmt: skip
    for k in b.rng.permutation(4)[: int(b.rng.integers(1, 5))]:
        dx, dy, turn = sides[int(k)]
        cx, cy = at(dx + b.u(-0.1, 0.1), dy)
        _chair(b, cx, cy, yaw + turn + b.u(-0.3, 0.3))


def _chair(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A seat on four legs and a back (at local -x: the chair faces +x)."""
    at = _frame(x, y, yaw)
    seat = b.u(0.42, 0.48)
    b.box(*at(0, 0), seat, (0.22, 0.22, 0.02), yaw)
    b.box(*at(-0.2, 0), seat + 0.25, (0.02, 0.22, 0.23), yaw)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(*at(sx * 0.19, sy * 0.19), (seat - 0.02) / 2, (0.02, 0.02, (seat - 0.02) / 2), yaw)


def _floor_objects(b: _Builder) -> None:
    """Stools, stacked boxes, bins and balls anywhere on the floor (all below the cameras)."""
    for _ in range(int(b.rng.integers(0, 3))):  # stools
        if (p := b.spot(0.2, 0.4)) is not None:
            b.cyl(p[0], p[1], 0.03, 0.0, 0.45)
            b.cyl(p[0], p[1], b.u(0.15, 0.2), 0.45, 0.49)
            b.cyl(p[0], p[1], 0.16, 0.0, 0.02)
    for _ in range(int(b.rng.integers(2, 6))):  # boxes, some stacked
        hx, hy, hz = b.u(0.1, 0.3), b.u(0.1, 0.3), b.u(0.08, 0.3)
        if (p := b.spot(math.sqrt(hx * hx + hy * hy), 0.4)) is not None:
            yaw = b.u(-math.pi, math.pi)
            b.box(p[0], p[1], hz, (hx, hy, hz), yaw)
            if b.rng.uniform() < 0.5:
                b.box(p[0], p[1], 2 * hz + 0.6 * hz, (0.7 * hx, 0.7 * hy, 0.6 * hz), yaw + b.u(-0.6, 0.6))
    for _ in range(int(b.rng.integers(1, 4))):  # bins and balls
        r = b.u(0.1, 0.25)
        if (p := b.spot(r, 0.4)) is not None:
            if b.rng.uniform() < 0.6:
                b.cyl(p[0], p[1], r, 0.0, b.u(0.3, 0.8))
            else:
                b.ball(p[0], p[1], r, r)


def _on_wall(b: _Builder, wall: int, t: float, z: float, d: float, hw: float, hh: float) -> None:
    """A box on ``wall`` (0: x = 0, 1: x = width, 2: y = 0, 3: y = depth) at ``t`` along it, ``d`` half deep."""
    width, depth, _ = b.room.size
    if wall == 0:
        b.box(d, t, z, (d, hw, hh))
    elif wall == 1:
        b.box(width - d, t, z, (d, hw, hh))
    elif wall == 2:
        b.box(t, d, z, (hw, d, hh))
    else:
        b.box(t, depth - d, z, (hw, d, hh))


def _wall_fixtures(b: _Builder) -> None:
    """Door and window frames, pictures and boards, corner pipes, ceiling beams and hanging lamps."""
    width, depth, height = b.room.size
    for kind in range(int(b.rng.integers(4, 9))):
        wall = int(b.rng.integers(0, 4))
        along = width if wall in (2, 3) else depth
        if kind < 2:  # a door (kind 0) or window (kind 1) frame: two posts, a lintel, a panel or a sill
            hw, hh = b.u(0.4, 0.55), (1.0 if kind == 0 else b.u(0.4, 0.6))
            t, z = b.u(hw + 0.2, along - hw - 0.2), (hh if kind == 0 else b.u(0.9 + hh, height - hh - 0.2))
            for side in (-1, 1):
                _on_wall(b, wall, t + side * (hw + 0.04), z, 0.04, 0.04, hh + 0.04)
            _on_wall(b, wall, t, z + hh + 0.04, 0.04, hw + 0.08, 0.04)
            if kind == 0:
                _on_wall(b, wall, t, z, 0.015, hw, hh)
            else:
                _on_wall(b, wall, t, z - hh - 0.03, 0.09, hw + 0.1, 0.025)
        else:  # a picture, board or box on the wall
            hw, hh, d = b.u(0.1, 0.6), b.u(0.1, 0.5), b.u(0.01, 0.12)
            _on_wall(b, wall, b.u(hw + 0.1, along - hw - 0.1), b.u(0.3 + hh, height - hh - 0.2), d, hw, hh)
    for _ in range(int(b.rng.integers(0, 3))):  # pipes in the corners
        cx, cy = (0.0, width)[int(b.rng.integers(0, 2))], (0.0, depth)[int(b.rng.integers(0, 2))]
        r = b.u(0.03, 0.07)
        b.cyl(abs(cx - r - b.u(0.02, 0.15)), abs(cy - r - b.u(0.02, 0.15)), r, 0.0, height)
    if b.rng.uniform() < 0.5:  # a beam across the ceiling
        hh = b.u(0.1, 0.2)
        if b.rng.uniform() < 0.5:
            b.box(b.u(1.0, width - 1.0), depth / 2, height - hh, (0.12, depth / 2, hh))
        else:
            b.box(width / 2, b.u(1.0, depth - 1.0), height - hh, (width / 2, 0.12, hh))
    for _ in range(int(b.rng.integers(1, 4))):  # hanging lamps, a cord and a shade, above the cameras
        x, y, low = b.u(0.8, width - 0.8), b.u(0.8, depth - 0.8), b.u(2.05, height - 0.3)
        b.cyl(x, y, 0.008, low, height)
        if b.rng.uniform() < 0.5:
            r = b.u(0.1, 0.2)
            b.ball(x, y, low + r, r)
        else:
            b.cyl(x, y, b.u(0.12, 0.25), low, low + b.u(0.1, 0.2))


def procedural_room(rng: np.random.Generator) -> Room:
    """A cluttered room drawn from ``rng`` (float64 draws only; see the module for its props).

    Args:
        rng: the generator.

    Returns:
        The room (3.5-6 m wide, 3-5 m deep, 2.5-3 m high).
    """
    width, depth, height = float(rng.uniform(3.5, 6.0)), float(rng.uniform(3.0, 5.0)), float(rng.uniform(2.5, 3.0))
    b = _Builder(Room((width, depth, height)), rng)
    wall_props = ((_shelf, 0.6, 0.18, (2, 5)), (_cabinet, 0.6, 0.23, (1, 3)), (_sofa, 1.2, 0.46, (0, 2)),
                  (_radiator, 0.5, 0.06, (0, 3)), (_plant, 0.35, 0.35, (1, 4)),
                  (_floor_lamp, 0.3, 0.3, (0, 3)))  # fmt: skip
    for make, radius, offset, (lo, hi) in wall_props:
        for _ in range(int(rng.integers(lo, hi))):
            if (p := b.wall_spot(radius, offset)) is None:
                continue
            if make in (_plant, _floor_lamp):
                make(b, p[0], p[1])
            else:
                make(b, *p)
    for _ in range(int(rng.integers(1, 3))):
        if (p := b.spot(1.0, 1.0)) is not None:
            _table(b, p[0], p[1], b.u(-math.pi, math.pi))
    _floor_objects(b)
    _wall_fixtures(b)
    return b.room
