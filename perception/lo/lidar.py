"""Two planar lidars modelled on the Hokuyo URG-04LX-UG01 (paper Sec. IV-B), ray cast in 2-D.

The URG-04LX turns its mirror at 600 rpm (one revolution per 100 ms) in 1024 angular steps and
measures on 682 of them, a 239.4° field of view centred on the sensor's +x axis, swept
counter-clockwise from -119.7° to +119.7°. Ranges are 0.02–5.6 m; the datasheet accuracy is
±10 mm, modelled here as Gaussian noise with σ = 10 mm, and ranges are reported in whole mm.

**Motion skew.** Each beam is measured at its own time ``scan_start + i * 100 ms / 1024``, from
the robot pose at that instant (linearly interpolated from the 200 Hz trajectory), so a scan taken
while moving is not a rigid snapshot: a sweep spans 66.6 ms, 3.3 cm of travel at 0.5 m/s and
3.8° at 1 rad/s. At constant velocity two consecutive scans are skewed almost alike, so skew
alone mostly shows as a small bias (a turn reads ~1.6 % slow: the mirror turns at 2π / 0.1 s
and the robot at 1 rad/s) plus residuals where the velocity changes. What makes registration
residuals grow once the robot moves is the sampling: standing still, the beams and the voxel
centroids land on the same wall spots in both scans; moving, they land elsewhere, and edges of
the field of view and cone shadows bring in unmatched points. Strict error thresholds therefore
pass while standing still and cut out while moving.

Two lidars are mounted front and back (``DEFAULT_MOUNTS``): at x = ±0.2 m on the robot's
centreline, the back one turned by π, their sweeps offset by half a period (50 ms) so their
scans interleave at 20 Hz. The front lidar's first scan starts at t = 0.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from perception.lo.rooms import Room


@dataclass(frozen=True)
class LidarModel:
    """Beam geometry and timing of one planar lidar; angles in rad, times in s, ranges in m."""

    beams: int = 682
    steps_per_rev: int = 1024
    scan_period: float = 0.1
    range_min: float = 0.02
    range_max: float = 5.6
    range_sigma: float = 0.01
    #: ranges are reported in whole millimetres
    range_resolution: float = 0.001

    @property
    def angle_increment(self) -> float:
        return 2.0 * math.pi / self.steps_per_rev

    @property
    def time_increment(self) -> float:
        """Time between consecutive beams (s): one angular step of the mirror."""
        return self.scan_period / self.steps_per_rev

    @property
    def angle_min(self) -> float:
        return -0.5 * (self.beams - 1) * self.angle_increment

    @property
    def fov(self) -> float:
        """Field of view (rad), 239.4° for the URG-04LX."""
        return (self.beams - 1) * self.angle_increment

    @property
    def sweep_duration(self) -> float:
        """Time from the first to the last beam of a scan (s), 66.6 ms."""
        return (self.beams - 1) * self.time_increment

    def angles(self) -> np.ndarray:
        """Beam angles in the sensor frame, (beams,), counter-clockwise from ``angle_min``."""
        return self.angle_min + np.arange(self.beams) * self.angle_increment

    def beam_offsets(self) -> np.ndarray:
        """Beam times relative to the scan start (s), (beams,)."""
        return np.arange(self.beams) * self.time_increment


URG_04LX = LidarModel()


@dataclass(frozen=True)
class LidarMount:
    """Sensor pose on the robot — position ``x``, ``y`` (m) and ``yaw`` (rad) in the robot
    frame — and ``phase`` (s), the start time of the lidar's first scan."""

    name: str
    x: float
    y: float
    yaw: float
    phase: float = 0.0

    def to_dict(self) -> dict[str, float | str]:
        return asdict(self)


DEFAULT_MOUNTS: tuple[LidarMount, ...] = (
    LidarMount("front", 0.2, 0.0, 0.0, 0.0),
    LidarMount("back", -0.2, 0.0, math.pi, 0.05),
)


def cast_rays(
    origins: np.ndarray, directions: np.ndarray, room: Room, chunk: int = 16384
) -> np.ndarray:
    """Distance (R,) along unit ``directions`` (R, 2) from ``origins`` (R, 2) to the first wall
    or cone of ``room``; +inf where a ray hits nothing."""
    origins = np.asarray(origins, dtype=float)
    directions = np.asarray(directions, dtype=float)
    out = np.full(len(origins), np.inf)
    a, e = room.segments[:, 0], room.segments[:, 1] - room.segments[:, 0]
    centres, radii = room.circles[:, :2], room.circles[:, 2]
    for s in range(0, len(origins), chunk):
        o, d = origins[s : s + chunk, None, :], directions[s : s + chunk, None, :]
        best = np.full(len(o), np.inf)
        if len(a):
            # o + t d = a + u e, solved with 2-D cross products
            denom = d[..., 0] * e[None, :, 1] - d[..., 1] * e[None, :, 0]
            ao = a[None] - o
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (ao[..., 0] * e[None, :, 1] - ao[..., 1] * e[None, :, 0]) / denom
                u = (ao[..., 0] * d[..., 1] - ao[..., 1] * d[..., 0]) / denom
            hit = (np.abs(denom) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
            best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
        if len(centres):
            f = o - centres[None]
            b = np.sum(d * f, axis=-1)
            disc = b * b - (np.sum(f * f, axis=-1) - radii[None] ** 2)
            with np.errstate(invalid="ignore"):
                t = -b - np.sqrt(disc)
            hit = (disc >= 0) & (t > 0)
            best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
        out[s : s + chunk] = best
    return out


def interpolate_pose(t: np.ndarray, pose: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Robot pose ``[x, y, yaw]`` (T, 3) at times ``t`` (T,), linearly interpolated to ``query``
    (any shape) -> (..., 3). ``yaw`` must be continuous (unwrapped), as integrate_pose gives it."""
    q = np.asarray(query, dtype=float)
    flat = q.ravel()
    cols = [np.interp(flat, t, pose[:, k]) for k in range(3)]
    return np.stack(cols, axis=-1).reshape(q.shape + (3,))


def scan_starts(mount: LidarMount, model: LidarModel, t_end: float) -> np.ndarray:
    """Start times (s) of the complete scans of ``mount`` that end by ``t_end``."""
    last = t_end - model.sweep_duration - mount.phase
    if last < 0:
        return np.zeros(0)
    count = int(math.floor(last / model.scan_period + 1e-9)) + 1
    return mount.phase + np.arange(count) * model.scan_period


def simulate_scans(
    room: Room,
    t: np.ndarray,
    pose: np.ndarray,
    rng: np.random.Generator,
    model: LidarModel = URG_04LX,
    mounts: tuple[LidarMount, ...] = DEFAULT_MOUNTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan ``room`` with every lidar in ``mounts`` while the robot follows ``pose`` (T, 3) at
    times ``t`` (T,).

    Returns ``(scan_t, lidar, ranges)`` sorted by time: scan start times (S,) in s, the index of
    the mount that took each scan (S,) int8, and ranges (S, beams) float32 in m, NaN where a
    beam is out of range (nothing within 0.02-5.6 m).
    """
    t = np.asarray(t, dtype=float)
    pose = np.asarray(pose, dtype=float)
    angles, offsets = model.angles(), model.beam_offsets()
    all_t, all_id, all_r = [], [], []
    for i, mount in enumerate(mounts):
        starts = scan_starts(mount, model, float(t[-1]))
        beam_t = starts[:, None] + offsets[None, :]
        robot = interpolate_pose(t, pose, beam_t)  # (S, B, 3): skew, one pose per beam
        c, s = np.cos(robot[..., 2]), np.sin(robot[..., 2])
        ox = robot[..., 0] + c * mount.x - s * mount.y
        oy = robot[..., 1] + s * mount.x + c * mount.y
        heading = robot[..., 2] + mount.yaw + angles[None, :]
        dirs = np.stack([np.cos(heading), np.sin(heading)], axis=-1).reshape(-1, 2)
        true = cast_rays(np.stack([ox, oy], axis=-1).reshape(-1, 2), dirs, room)
        true = true.reshape(len(starts), model.beams)
        noisy = true + model.range_sigma * rng.standard_normal(true.shape)
        noisy = np.round(noisy / model.range_resolution) * model.range_resolution
        ok = np.isfinite(true) & (noisy >= model.range_min) & (noisy <= model.range_max)
        all_t.append(starts)
        all_id.append(np.full(len(starts), i, dtype=np.int8))
        all_r.append(np.where(ok, noisy, np.nan).astype(np.float32))
    scan_t = np.concatenate(all_t)
    order = np.argsort(scan_t, kind="stable")
    return scan_t[order], np.concatenate(all_id)[order], np.concatenate(all_r)[order]
