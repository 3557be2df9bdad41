"""Ground truth from a motion-capture system, as in the paper (Sec. IV-B).

Poses come at 200 Hz; they are downsampled to 10 Hz and differentiated numerically into the
body velocity ``[vx, vy, omega]`` that SSE compares the filter against.
"""

from __future__ import annotations

import numpy as np


def body_velocity_from_poses(
    t: np.ndarray, pose: np.ndarray, rate: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Downsample poses ``pose`` (M, 3) = ``[x, y, yaw]`` at times ``t`` (M,) to ``rate`` Hz and
    differentiate by finite differences between consecutive samples.

    Returns ``(t_mid, v_body)``: midpoint times (K,) and body velocity (K, 3), rotated into the
    robot frame with the midpoint heading.
    """
    t = np.asarray(t, dtype=float)
    pose = np.asarray(pose, dtype=float)
    if t.size < 2:
        raise ValueError("need at least two motion-capture poses")
    step = max(1, int(round((1.0 / rate) / np.median(np.diff(t)))))
    ts, ps = t[::step], pose[::step]
    dt = np.diff(ts)
    yaw = np.unwrap(ps[:, 2])
    dx, dy, dyaw = np.diff(ps[:, 0]), np.diff(ps[:, 1]), np.diff(yaw)
    mid_yaw = yaw[:-1] + 0.5 * dyaw
    c, s = np.cos(mid_yaw), np.sin(mid_yaw)
    vx = (c * dx + s * dy) / dt
    vy = (-s * dx + c * dy) / dt
    return ts[:-1] + 0.5 * dt, np.stack([vx, vy, dyaw / dt], axis=-1)
