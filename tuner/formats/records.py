"""The two records every file format reads into and writes from.

* :class:`Trajectory` — timed 6-DoF poses: ``t`` (N,) s, ``position`` (N, 3) m, ``orientation``
  (N, 4) unit quaternions ``[qx, qy, qz, qw]`` (body -> world, scalar last as in ROS and TUM);
* :class:`VelocityTrack` — timed body velocities: ``t`` (N,) s and ``v`` (N, 3) planar
  ``[vx, vy, wz]`` or (N, 6) ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s, body frame).

Both validate on construction (non-empty, finite, strictly increasing times, shapes); a
violation is a ``ValueError`` that readers prefix with the file and line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.poses import (
    body_twist,
    integrate_planar,
    integrate_twist,
    normalize_quaternions,
    planar_body_velocity,
    quat_from_yaw,
    yaw_from_quaternions,
)

#: Largest accepted deviation of a quaternion's norm from 1 (files round to a few digits; a
#: larger deviation means the columns are something else).
QUATERNION_NORM_TOLERANCE = 1e-2


@dataclass(frozen=True)
class Trajectory:
    """Timed poses; see the module docstring for shapes and units."""

    t: np.ndarray
    position: np.ndarray
    orientation: np.ndarray

    def __post_init__(self) -> None:
        t = _times(self.t)
        position = np.asarray(self.position, dtype=float)
        orientation = np.asarray(self.orientation, dtype=float)
        if position.shape != (len(t), 3):
            raise ValueError(f"position must have shape ({len(t)}, 3), got {position.shape}")
        if orientation.shape != (len(t), 4):
            raise ValueError(f"orientation must have shape ({len(t)}, 4), got {orientation.shape}")
        for name, arr in (("position", position), ("orientation", orientation)):
            bad = ~np.isfinite(arr).all(axis=1)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ValueError(f"pose {k}: {name} {arr[k].tolist()} is not finite")
        norm = np.linalg.norm(orientation, axis=1)
        off = np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE
        if off.any():
            k = int(np.flatnonzero(off)[0])
            raise ValueError(f"pose {k}: quaternion {orientation[k].tolist()} is not a unit "
                             f"quaternion (norm {norm[k]:.6g})")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "orientation", normalize_quaternions(orientation))

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def from_planar(cls, t: np.ndarray, pose: np.ndarray) -> Trajectory:
        """From planar poses ``pose`` (N, 3) ``[x, y, yaw]`` (m, m, rad), at z = 0."""
        pose = np.asarray(pose, dtype=float)
        if pose.ndim != 2 or pose.shape[1] != 3:
            raise ValueError(f"planar poses must have shape (N, 3), got {pose.shape}")
        position = np.column_stack([pose[:, :2], np.zeros(len(pose))])
        return cls(t, position, quat_from_yaw(pose[:, 2]))

    def planar(self) -> np.ndarray:
        """Planar poses (N, 3) ``[x, y, yaw]``: position x, y (m) and the z-y-x Euler yaw (rad,
        unwrapped), as motion capture is stored in recordings."""
        return np.column_stack([self.position[:, :2], np.unwrap(
            yaw_from_quaternions(self.orientation))])

    def body_velocity(self, planar: bool = True, rate: float | None = None) -> VelocityTrack:
        """Body velocities by finite differences (:mod:`perception.poses`, midpoint convention),
        downsampled to ``rate`` Hz first when given: planar ``[vx, vy, wz]`` or the 6-DoF twist."""
        if planar:
            t, v = planar_body_velocity(self.t, self.planar(), rate=rate)
        else:
            t, v = body_twist(self.t, self.position, self.orientation, rate=rate)
        return VelocityTrack(t, v)


@dataclass(frozen=True)
class VelocityTrack:
    """Timed body velocities; see the module docstring for shapes and units."""

    t: np.ndarray
    v: np.ndarray

    def __post_init__(self) -> None:
        t = _times(self.t)
        v = np.asarray(self.v, dtype=float)
        if v.ndim != 2 or v.shape[0] != len(t) or v.shape[1] not in (3, 6):
            raise ValueError(f"velocities must have shape ({len(t)}, 3) or ({len(t)}, 6), "
                             f"got {v.shape}")
        bad = ~np.isfinite(v).all(axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(f"velocity {k}: {v[k].tolist()} is not finite")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "v", v)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def planar(self) -> bool:
        """True for ``[vx, vy, wz]`` (N, 3), False for the 6-DoF twist (N, 6)."""
        return self.v.shape[1] == 3

    def to_trajectory(self, start: float) -> Trajectory:
        """Poses at ``[start, *t]`` s from the origin (facing +x): each velocity is the motion
        over the interval that ends at its stamp, as an odometry reports it (the inverse of the
        command backend's reading of TUM poses; :mod:`perception.poses`, midpoint). Planar
        tracks stay at z = 0."""
        t = np.concatenate([[float(start)], self.t])
        if self.planar:
            return Trajectory.from_planar(t, integrate_planar(t, self.v))
        return Trajectory(t, *integrate_twist(t, self.v))

    def to_planar(self) -> VelocityTrack:
        """The planar components ``[vx, vy, wz]`` of a 6-DoF track (itself if already planar)."""
        return self if self.planar else VelocityTrack(self.t, self.v[:, [0, 1, 5]])


def _times(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"times must be a 1-D array, got shape {t.shape}")
    if len(t) == 0:
        raise ValueError("no samples")
    bad = ~np.isfinite(t)
    if bad.any():
        raise ValueError(f"time {int(np.flatnonzero(bad)[0])} is not finite")
    steps = np.diff(t)
    if (steps <= 0).any():
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ValueError(f"times must increase strictly: sample {k} at {float(t[k])!r} s comes "
                         f"after {float(t[k - 1])!r} s")
    return t
