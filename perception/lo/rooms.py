"""The two LO test areas of the paper (Sec. IV-B, Fig. 2) as 2-D geometry in the world frame.

The world frame is the robot's start pose: the robot starts at the origin facing +x, drives 1 m
forward to (1, 0) and turns in place there (Sec. IV-D). Units are metres.

* ``clear``: an empty 6 × 5 m room, x ∈ [-2.5, 3.5], y ∈ [-2.3, 2.7]. A rectangle alone would
  already constrain ICP in both axes, but the paper's room is not a perfect box either: a cabinet
  stands against the far side wall, a door recess cuts into the near one and a square pillar
  stands in a corner, so that a scan has corners at several ranges and bearings.
* ``clutter``: the same room with traffic cones (circles of radius 0.15 m, the base of a
  ~0.3 m cone) scattered with a fixed seed, kept clear of the robot's path and of the walls.

Geometry is ``segments`` (K, 2, 2) — K wall pieces from ``[x0, y0]`` to ``[x1, y1]`` — and
``circles`` (C, 3) — ``[cx, cy, radius]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CONTEXTS: tuple[str, ...] = ("clear", "clutter")

#: The main rectangle of the room (m); the door recess reaches 0.4 m below ``ROOM_Y[0]``.
ROOM_X = (-2.5, 3.5)
ROOM_Y = (-2.3, 2.7)

#: Seed of the cone layout; fixed so every recording of ``clutter`` sees the same room.
CONE_SEED = 20
CONE_COUNT = 14
CONE_RADIUS = 0.15
#: Cones keep this far (m, centre to segment) from the robot's straight path (0,0)-(1,0): the
#: robot's half-width, the cone and a margin, so neither the body nor the turn touches a cone.
PATH_CLEARANCE = 0.75
WALL_CLEARANCE = 0.35
CONE_SPACING = 0.5


@dataclass(frozen=True)
class Room:
    """A planar room: ``segments`` (K, 2, 2) and ``circles`` (C, 3), metres, world frame."""

    name: str
    segments: np.ndarray
    circles: np.ndarray

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the walls."""
        pts = self.segments.reshape(-1, 2)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _polyline(vertices: list[tuple[float, float]], closed: bool = True) -> np.ndarray:
    v = np.asarray(vertices, dtype=float)
    w = np.roll(v, -1, axis=0) if closed else v[1:]
    return np.stack([v[: len(w)], w], axis=1)


def _walls() -> np.ndarray:
    outer = _polyline(
        [
            (-2.5, -2.3),
            (1.8, -2.3),  # door recess, 1 m wide and 0.4 m deep, in the near side wall
            (1.8, -2.7),
            (2.8, -2.7),
            (2.8, -2.3),
            (3.5, -2.3),
            (3.5, 2.7),
            (1.5, 2.7),  # cabinet, 1.2 m wide and 0.5 m deep, against the far side wall
            (1.5, 2.2),
            (0.3, 2.2),
            (0.3, 2.7),
            (-2.5, 2.7),
        ]
    )
    pillar = _polyline([(-1.65, 1.35), (-1.35, 1.35), (-1.35, 1.65), (-1.65, 1.65)])
    return np.concatenate([outer, pillar])


def _point_segment_distance(p: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (P, K) from points ``p`` (P, 2) to ``segments`` (K, 2, 2)."""
    a, b = segments[:, 0], segments[:, 1]
    ab = b - a
    rel = p[:, None, :] - a[None]
    u = np.clip(np.sum(rel * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
    return np.linalg.norm(rel - u[..., None] * ab, axis=-1)


def _cones(walls: np.ndarray) -> np.ndarray:
    """Rejection-sample the cone layout with :data:`CONE_SEED` (deterministic)."""
    rng = np.random.default_rng(CONE_SEED)
    path = np.array([[[0.0, 0.0], [1.0, 0.0]]])
    lo = np.array([ROOM_X[0], ROOM_Y[0]]) + WALL_CLEARANCE
    hi = np.array([ROOM_X[1], ROOM_Y[1]]) - WALL_CLEARANCE
    box = walls.reshape(-1, 2)
    cones: list[np.ndarray] = []
    for _ in range(10_000):
        if len(cones) == CONE_COUNT:
            break
        c = rng.uniform(box.min(axis=0), box.max(axis=0))
        if not np.all((lo < c) & (c < hi)):
            continue
        if _point_segment_distance(c[None], path).min() < PATH_CLEARANCE:
            continue
        if _point_segment_distance(c[None], walls).min() < WALL_CLEARANCE:
            continue
        if cones and np.linalg.norm(np.asarray(cones) - c, axis=1).min() < CONE_SPACING:
            continue
        cones.append(c)
    arr = np.asarray(cones)
    return np.column_stack([arr, np.full(len(arr), CONE_RADIUS)])


def make_room(context: str) -> Room:
    """The room of LO context ``context`` ('clear' or 'clutter')."""
    if context not in CONTEXTS:
        raise ValueError(f"unknown LO context '{context}'; choose clear or clutter")
    walls = _walls()
    circles = _cones(walls) if context == "clutter" else np.zeros((0, 3))
    return Room(name=context, segments=walls, circles=circles)
