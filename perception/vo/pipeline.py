"""The VO pipeline of paper Sec. IV-B: LK on a point grid, RANSAC rigid fit, body velocity.

Pure numerics on uint8 frames; no simulation here. Per frame pair:

1. track a regular ``grid_dim × grid_dim`` grid of points (inset by :data:`GRID_MARGIN` of the
   image on each side) from the earlier frame into the later one with pyramidal Lucas-Kanade
   (``cv2.calcOpticalFlowPyrLK``: window ``lk_window``², ``lk_pyramid`` levels above the base,
   at most :data:`LK_MAX_ITERATIONS` iterations or until a step is shorter than ``lk_min_eps``
   px);
2. drop tracks with status 0 or an LK error (mean absolute grey-level difference between the
   patches) above ``lk_max_error``;
3. fit a 4-DOF similarity with ``cv2.estimateAffinePartial2D`` and RANSAC, inlier threshold
   ``ransac_max_error × image width`` px (at least :data:`MIN_RANSAC_THRESHOLD_PX`: OpenCV
   accepts 0 but then only the minimal sample is ever an inlier);
4. no observation (the sensor "cuts out") when fewer than :data:`MIN_TRACKS` tracks or
   inliers survive, or the fit fails;
5. convert the image motion into the robot's displacement and divide by the frame interval.

Conventions (see :mod:`perception.vo.camera`): image ``u`` = -y_body, ``v`` = -x_body, optical
axis at the image centre ``c`` = the rotation centre. With image points taken relative to ``c``,
the fit is ``q_curr = σ R(φ) q_prev + t``. Then

* ``φ`` is the yaw change (the image-to-body map is a reflection, which turns the floor's
  apparent clockwise rotation back into a counter-clockwise yaw);
* the displacement in the *later* body frame is ``d_k = -scale · J t`` with
  ``J = [[0, -1], [-1, 0]]``, i.e. ``(dx, dy) = scale · (t_v, t_u)``: the floor appears to move
  backwards (+v) when the robot drives forwards;
* in the earlier body frame it is ``d = R(φ) d_k``, and the body velocity over the interval is
  ``[d_x, d_y, φ] / dt`` (m/s, m/s, rad/s), stamped at the later frame's time.

``σ`` (scale change) is ignored: the camera's height is fixed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from perception.params import VO_SPACE

#: Fewest surviving tracks and RANSAC inliers that make an observation.
MIN_TRACKS = 6
#: LK iterations per pyramid level at most (the count half of the termination criteria).
LK_MAX_ITERATIONS = 30
#: The grid is inset by this fraction of the image on each side, so points stay in view.
GRID_MARGIN = 0.1
#: Smallest RANSAC reprojection threshold in px (Table I's range starts at 0).
MIN_RANSAC_THRESHOLD_PX = 1e-3


@dataclass(frozen=True)
class VOParams:
    """The six tuned VO parameters (Table I) in physical units."""

    grid_dim: int = 20
    lk_min_eps: float = 0.283
    lk_window: int = 21
    lk_pyramid: int = 3
    lk_max_error: float = 7.5
    ransac_max_error: float = 0.01

    @classmethod
    def from_physical(cls, params: Mapping[str, int | float]) -> VOParams:
        """From ``{name: value}`` as made by ``VO_SPACE.to_physical``; raises ValueError on
        missing, unknown or out-of-range values."""
        VO_SPACE.to_theta(params)
        return cls(
            grid_dim=int(params["grid_dim"]),
            lk_min_eps=float(params["lk_min_eps"]),
            lk_window=int(params["lk_window"]),
            lk_pyramid=int(params["lk_pyramid"]),
            lk_max_error=float(params["lk_max_error"]),
            ransac_max_error=float(params["ransac_max_error"]),
        )

    @property
    def criteria(self) -> tuple[int, int, float]:
        return (
            cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
            LK_MAX_ITERATIONS,
            self.lk_min_eps,
        )

    def ransac_threshold_px(self, width: int) -> float:
        return max(self.ransac_max_error * width, MIN_RANSAC_THRESHOLD_PX)


@functools.lru_cache(maxsize=64)
def grid_points(height: int, width: int, grid_dim: int) -> np.ndarray:
    """The tracked grid, (grid_dim², 1, 2) float32 pixel coordinates ``(u, v)``."""
    us = np.linspace(GRID_MARGIN * (width - 1), (1 - GRID_MARGIN) * (width - 1), grid_dim)
    vs = np.linspace(GRID_MARGIN * (height - 1), (1 - GRID_MARGIN) * (height - 1), grid_dim)
    uu, vv = np.meshgrid(us, vs)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=-1).astype(np.float32).reshape(-1, 1, 2)
    pts.setflags(write=False)
    return pts


def image_motion(
    prev: np.ndarray, curr: np.ndarray, params: VOParams
) -> tuple[np.ndarray, int] | None:
    """Steps 1-4: the similarity ``(2, 3)`` about the image centre and its inlier count, or
    None when the frame pair yields no observation."""
    h, w = prev.shape
    pts = grid_points(h, w, params.grid_dim)
    win = (params.lk_window, params.lk_window)
    nxt, status, err = cv2.calcOpticalFlowPyrLK(
        prev, curr, pts, None, winSize=win, maxLevel=params.lk_pyramid,
        criteria=params.criteria,
    )
    if nxt is None:
        return None
    ok = (status.ravel() == 1) & (err.ravel() <= params.lk_max_error)
    if np.count_nonzero(ok) < MIN_TRACKS:
        return None
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0], np.float32)
    src = pts[ok] - centre
    dst = nxt[ok] - centre
    model, inliers = cv2.estimateAffinePartial2D(
        src, dst, method=cv2.RANSAC, ransacReprojThreshold=params.ransac_threshold_px(w),
    )
    if model is None or inliers is None:
        return None
    count = int(np.count_nonzero(inliers))
    if count < MIN_TRACKS or not np.isfinite(model).all():
        return None
    return model, count


def motion_to_velocity(model: np.ndarray, scale_m_per_px: float, dt: float) -> np.ndarray:
    """Step 5: similarity about the image centre -> body velocity ``[vx, vy, ω]`` (3,)."""
    a, b = float(model[0, 0]), float(model[1, 0])
    phi = math.atan2(b, a)
    tu, tv = float(model[0, 2]), float(model[1, 2])
    # d_k = -scale · J t: the floor appears to move backwards (+v) as the robot drives forwards.
    dxk, dyk = scale_m_per_px * tv, scale_m_per_px * tu
    c, s = math.cos(phi), math.sin(phi)
    return np.array([c * dxk - s * dyk, s * dxk + c * dyk, phi]) / dt


def estimate_motion(
    prev: np.ndarray,
    curr: np.ndarray,
    params: VOParams,
    scale_m_per_px: float,
    dt: float,
) -> np.ndarray | None:
    """Body velocity (3,) ``[vx, vy, ω]`` (m/s, m/s, rad/s) over the interval ``dt`` s between
    uint8 frames ``prev`` and ``curr`` (H, W), or None when there is no observation."""
    found = image_motion(prev, curr, params)
    if found is None:
        return None
    return motion_to_velocity(found[0], scale_m_per_px, dt)


def run_pipeline(
    frames: np.ndarray,
    frame_t: np.ndarray,
    params: VOParams | Mapping[str, int | float],
    scale_m_per_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Run over frames (F, H, W) uint8 at times ``frame_t`` (F,) s.

    Returns ``(times (M,), velocities (M, 3))``: one observation per successful frame pair,
    stamped with the later frame's time.
    """
    if not isinstance(params, VOParams):
        params = VOParams.from_physical(params)
    frame_t = np.asarray(frame_t, dtype=float)
    if len(frames) != len(frame_t):
        raise ValueError(f"{len(frames)} frames but {len(frame_t)} frame times")
    times: list[float] = []
    vels: list[np.ndarray] = []
    for k in range(1, len(frames)):
        dt = frame_t[k] - frame_t[k - 1]
        v = estimate_motion(frames[k - 1], frames[k], params, scale_m_per_px, dt)
        if v is not None:
            times.append(frame_t[k])
            vels.append(v)
    if not vels:
        return np.zeros(0), np.zeros((0, 3))
    return np.asarray(times), np.stack(vels)
