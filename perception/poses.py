"""Body velocities from timed poses, by finite differences on SE(2) and SE(3).

A user's odometry or ground truth often comes as poses (a TUM file, a motion-capture topic), while
the filter and SSE work on the body velocity (paper Sec. IV-B: mocap poses differentiated into
``[vx, vy, omega]``). Two functions:

* :func:`planar_body_velocity` — poses ``[x, y, yaw]`` -> ``[vx, vy, omega]``, the
  generalisation of :func:`perception.mocap.body_velocity_from_poses` (same result on the same
  input with ``rate=10``);
* :func:`body_twist` — positions and unit quaternions ``[qx, qy, qz, qw]`` -> the body twist
  ``[vx, vy, vz, wx, wy, wz]``;
* :func:`integrate_planar` and :func:`integrate_twist` — the inverse of the two with
  ``method="midpoint"``: body velocities over consecutive intervals -> poses (the filter's
  estimate as a trajectory for ``evo``).

Between consecutive (kept) samples ``k`` and ``k+1``, ``dt = t[k+1] - t[k]``, with the relative
rotation ``R_k^T R_{k+1} = exp(phi)`` (``phi`` the rotation vector, angle at most π) and the
displacement ``dp = p[k+1] - p[k]`` in the world frame:

* ``omega = phi / dt`` (rad/s, body frame);
* ``method="midpoint"`` (default): ``v = R_mid^T dp / dt`` with the midpoint attitude
  ``R_mid = R_k exp(phi / 2)`` — the convention of the motion-capture truth and of the LO
  pipeline, so observations and truth are the same finite difference. For a constant twist the
  velocity component along the rotation axis is exact and the perpendicular part reads
  ``sinc(|phi| / 2)`` too small (1 - |phi|²/24: 4e-4 relative at 10 Hz and 1 rad/s);
* ``method="log"``: the SE(3) logarithm ``v = V(phi)^{-1} R_k^T dp / dt``, exact for a twist
  that is constant between samples.

On planar motion (rotation about z only) :func:`body_twist` gives exactly
:func:`planar_body_velocity` in its ``vx, vy, wz`` components, for either method.

Quaternions are scalar-last (xyzw, the ROS and TUM order). ``q`` and ``-q`` are the same
attitude; sign flips between samples (common in recorded data) are handled by taking the
relative rotation with a non-negative scalar part. Quaternions are renormalised; a zero or
non-finite one is an error.

Downsampling (``rate`` in Hz) keeps every ``step``-th sample with
``step = max(1, round((1 / rate) / median(dt)))``, as the motion-capture path does (200 Hz ->
10 Hz): differentiating noisy poses at a high rate amplifies their noise by ``1 / dt``.

Outputs are stamped at interval midpoints ``t[k] + dt / 2`` (s). Pure numerics: no files.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

Method = Literal["midpoint", "log"]

#: Below this rotation angle (rad) the series expansions replace the closed forms.
_SMALL_ANGLE = 1e-4


def planar_body_velocity(
    t: np.ndarray,
    pose: np.ndarray,
    rate: float | None = None,
    method: Method = "midpoint",
) -> tuple[np.ndarray, np.ndarray]:
    """Body velocity of planar poses.

    ``t`` (N,) s strictly increasing, ``pose`` (N, 3) ``[x, y, yaw]`` (m, m, rad; yaw may wrap,
    it is unwrapped here). ``rate`` (Hz): downsample first (None: use every sample).

    Returns ``(t_mid, v)``: interval midpoints (K,) s and ``[vx, vy, omega]`` (K, 3) in m/s,
    m/s, rad/s in the robot frame, K = kept samples - 1.
    """
    t, pose = _check_times_values(t, pose, 3, "pose")
    _check_method(method)
    ts, ps = _downsample(t, pose, rate)
    dt = np.diff(ts)
    yaw = np.unwrap(ps[:, 2])
    dx, dy, dyaw = np.diff(ps[:, 0]), np.diff(ps[:, 1]), np.diff(yaw)
    mid_yaw = yaw[:-1] + 0.5 * dyaw
    c, s = np.cos(mid_yaw), np.sin(mid_yaw)
    vx = (c * dx + s * dy) / dt
    vy = (-s * dx + c * dy) / dt
    if method == "log":
        # V(θ)^{-1} R(-yaw_k) = R(-θ/2) R(-yaw_k) / sinc(θ/2) in 2-D.
        gain = 1.0 / np.sinc(dyaw / (2.0 * np.pi))
        vx, vy = vx * gain, vy * gain
    return ts[:-1] + 0.5 * dt, np.stack([vx, vy, dyaw / dt], axis=-1)


def body_twist(
    t: np.ndarray,
    position: np.ndarray,
    orientation: np.ndarray,
    rate: float | None = None,
    method: Method = "midpoint",
) -> tuple[np.ndarray, np.ndarray]:
    """Body twist of 6-DoF poses.

    ``t`` (N,) s strictly increasing, ``position`` (N, 3) m in the world frame, ``orientation``
    (N, 4) unit quaternions ``[qx, qy, qz, qw]`` (body -> world). ``rate`` (Hz): downsample
    first (None: use every sample).

    Returns ``(t_mid, twist)``: interval midpoints (K,) s and ``[vx, vy, vz, wx, wy, wz]``
    (K, 6) in m/s and rad/s, expressed in the body frame.
    """
    t, position = _check_times_values(t, position, 3, "position")
    _, orientation = _check_times_values(t, orientation, 4, "orientation")
    _check_method(method)
    q = normalize_quaternions(orientation)
    both = np.hstack([position, q])
    ts, kept = _downsample(t, both, rate)
    p, q = kept[:, :3], kept[:, 3:]
    dt = np.diff(ts)
    rel = quat_multiply(quat_conjugate(q[:-1]), q[1:])  # R_k^T R_{k+1}
    phi = rotation_vector(rel)
    dp_body = np.einsum("kji,kj->ki", quat_to_matrix(q[:-1]), np.diff(p, axis=0))  # R_k^T dp
    if method == "midpoint":
        lin = _rotate_by_vector(-0.5 * phi, dp_body)
    else:
        lin = _inverse_left_jacobian(phi, dp_body)
    twist = np.hstack([lin, phi]) / dt[:, None]
    return ts[:-1] + 0.5 * dt, twist


def integrate_planar(
    t: np.ndarray, v: np.ndarray, start: np.ndarray | None = None
) -> np.ndarray:
    """Planar poses from body velocities, the inverse of :func:`planar_body_velocity`
    (midpoint): ``v[k]`` (K, 3) ``[vx, vy, omega]`` (m/s, m/s, rad/s) is the velocity over
    ``[t[k], t[k+1]]``, ``t`` (K+1,) s strictly increasing; ``start`` ``[x, y, yaw]`` (default
    the origin facing +x). Returns poses (K+1, 3) ``[x, y, yaw]`` (m, m, rad, yaw unwrapped):
    ``yaw[k+1] = yaw[k] + omega dt`` and the displacement is ``[vx, vy] dt`` turned by the
    midpoint heading."""
    t, v = _check_intervals(t, v, 3)
    p0 = np.zeros(3) if start is None else np.asarray(start, dtype=float).reshape(3)
    dt = np.diff(t)
    yaw = p0[2] + np.concatenate([[0.0], np.cumsum(v[:, 2] * dt)])
    mid = yaw[:-1] + 0.5 * v[:, 2] * dt
    c, s = np.cos(mid), np.sin(mid)
    dx = (c * v[:, 0] - s * v[:, 1]) * dt
    dy = (s * v[:, 0] + c * v[:, 1]) * dt
    x = p0[0] + np.concatenate([[0.0], np.cumsum(dx)])
    y = p0[1] + np.concatenate([[0.0], np.cumsum(dy)])
    return np.stack([x, y, yaw], axis=-1)


def integrate_twist(
    t: np.ndarray,
    twist: np.ndarray,
    position: np.ndarray | None = None,
    orientation: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """6-DoF poses from body twists, the inverse of :func:`body_twist` (midpoint):
    ``twist[k]`` (K, 6) ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s, body frame) over
    ``[t[k], t[k+1]]``, ``t`` (K+1,) s. Starts at ``position`` (3,) m and ``orientation``
    (4,) xyzw (default: the identity). ``R[k+1] = R[k] exp(w dt)``, ``p[k+1] = p[k] +
    R[k] exp(w dt / 2) v dt``. Returns positions (K+1, 3) and unit quaternions (K+1, 4)."""
    t, twist = _check_intervals(t, twist, 6)
    p = np.zeros(3) if position is None else np.asarray(position, dtype=float).reshape(3)
    q = (np.array([0.0, 0.0, 0.0, 1.0]) if orientation is None
         else normalize_quaternions(np.asarray(orientation, dtype=float).reshape(1, 4))[0])
    dt = np.diff(t)[:, None]
    phi = twist[:, 3:] * dt
    steps = quat_from_rotation_vector(phi)
    half = quat_from_rotation_vector(0.5 * phi)
    positions, quats = [p], [q]
    # sequential by nature (each step turns by the attitude so far); ~2 µs per pose
    for k in range(len(phi)):
        mid = quat_multiply(q, half[k])
        p = p + quat_to_matrix(mid) @ (twist[k, :3] * dt[k, 0])
        q = quat_multiply(q, steps[k])
        q = q / np.linalg.norm(q)
        positions.append(p)
        quats.append(q)
    return np.array(positions), np.array(quats)


def _check_intervals(t: np.ndarray, v: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if t.ndim != 1 or len(t) < 1:
        raise ValueError(f"times must be a non-empty 1-D array, got shape {t.shape}")
    if v.shape != (len(t) - 1, width):
        raise ValueError(f"velocities must have shape ({len(t) - 1}, {width}) for {len(t)} "
                         f"times, got {v.shape}")
    if not np.isfinite(t).all() or not np.isfinite(v).all():
        raise ValueError("times and velocities must be finite")
    if (np.diff(t) <= 0).any():
        raise ValueError("times must increase strictly")
    return t, v


def normalize_quaternions(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) from ``q`` (N, 4); a zero or non-finite row is a ValueError."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1)
    bad = ~(np.isfinite(norm) & (norm > 1e-9))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise ValueError(f"orientation {k}: quaternion {q[k].tolist()} has no direction")
    return q / norm[..., None]


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse (..., 4) of unit quaternions ``q`` (..., 4), xyzw."""
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` (..., 4) of xyzw quaternions: rotation ``b`` then ``a``."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([v, w], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit xyzw quaternions ``q`` (..., 4)."""
    x, y, z, w = (q[..., i] for i in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_from_rotation_vector(phi: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternions (..., 4) of rotation vectors ``phi`` (..., 3) (rad)."""
    phi = np.asarray(phi, dtype=float)
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(θ/2)/θ, with its series near 0
    k = np.where(angle < _SMALL_ANGLE, 0.5 - angle**2 / 48.0,
                 np.sin(half) / np.where(angle < _SMALL_ANGLE, 1.0, angle))
    return np.concatenate([k * phi, np.cos(half)], axis=-1)


def rotation_vector(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) (rad, angle in [0, π]) of unit xyzw quaternions (..., 4);
    ``q`` and ``-q`` give the same vector."""
    q = np.where(q[..., 3:] < 0, -q, q)  # the shorter way round
    v, w = q[..., :3], np.clip(q[..., 3], -1.0, 1.0)
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # θ / sin(θ/2); arctan2 keeps the ratio accurate down to tiny s, and 2 / w at s = 0
    k = np.where(s > 0, angle / np.where(s > 0, s, 1.0), 2.0 / np.maximum(w, 1e-300))
    return k[..., None] * v


def _rotate_by_vector(phi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``exp(phi) x`` (K, 3) for rotation vectors ``phi`` (K, 3) (Rodrigues)."""
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    small = angle < _SMALL_ANGLE
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0 - angle**2 / 6.0, np.sin(angle) / safe)  # sin θ / θ
    b = np.where(small, 0.5 - angle**2 / 24.0, (1.0 - np.cos(angle)) / safe**2)
    cross = np.cross(phi, x)
    return x + a * cross + b * np.cross(phi, cross)


def _inverse_left_jacobian(phi: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``V(phi)^{-1} x`` (K, 3), with ``V`` the SO(3) left Jacobian that maps a constant body
    velocity times dt to the displacement in the start frame."""
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    small = angle < _SMALL_ANGLE
    safe = np.where(small, 1.0, angle)
    half = 0.5 * safe
    # (1 - (θ/2) cot(θ/2)) / θ², series 1/12 + θ²/720
    c = np.where(small, 1.0 / 12.0 + angle**2 / 720.0,
                 (1.0 - half * np.cos(half) / np.sin(half)) / safe**2)
    cross = np.cross(phi, x)
    return x - 0.5 * cross + c * np.cross(phi, cross)


def _check_method(method: str) -> None:
    if method not in ("midpoint", "log"):
        raise ValueError(f"unknown differentiation method {method!r}; use 'midpoint' or 'log'")


def _check_times_values(
    t: np.ndarray, values: np.ndarray, width: int, name: str
) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"times must be a 1-D array, got shape {t.shape}")
    if values.shape != (len(t), width):
        raise ValueError(f"{name} must have shape ({len(t)}, {width}), got {values.shape}")
    if len(t) < 2:
        raise ValueError(f"need at least two poses to differentiate, got {len(t)}")
    if not np.isfinite(t).all():
        raise ValueError(f"time {int(np.flatnonzero(~np.isfinite(t))[0])} is not finite")
    if not np.isfinite(values).all():
        k = int(np.flatnonzero(~np.isfinite(values).all(axis=1))[0])
        raise ValueError(f"{name} {k} is not finite: {values[k].tolist()}")
    steps = np.diff(t)
    if not (steps > 0).all():
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ValueError(f"times must increase strictly: t[{k}] = {float(t[k])!r} after "
                         f"{float(t[k - 1])!r}")
    return t, values


def _downsample(
    t: np.ndarray, values: np.ndarray, rate: float | None
) -> tuple[np.ndarray, np.ndarray]:
    if rate is None:
        return t, values
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
    step = max(1, int(round((1.0 / rate) / float(np.median(np.diff(t))))))
    ts, vs = t[::step], values[::step]
    if len(ts) < 2:
        raise ValueError(
            f"only one pose left after downsampling to {rate:g} Hz; the poses span "
            f"{t[-1] - t[0]:.6g} s"
        )
    return ts, vs


def quat_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit xyzw quaternions (N, 4), scalar part ≥ 0, of rotation matrices ``r`` (N, 3, 3)
    (Shepperd's method: the largest of w, x, y, z is found first, for accuracy)."""
    r = np.asarray(r, dtype=float)
    tr = np.trace(r, axis1=-2, axis2=-1)
    diag = np.stack([r[..., 0, 0], r[..., 1, 1], r[..., 2, 2], tr], axis=-1)
    best = np.argmax(diag, axis=-1)
    q = np.empty(r.shape[:-2] + (4,))
    # one formula per largest component, each well conditioned where it is chosen
    for i in range(4):
        m = best == i
        if not m.any():
            continue
        rm = r[m]
        if i == 3:
            w = 0.5 * np.sqrt(np.maximum(1.0 + tr[m], 0.0))
            f = 0.25 / w
            q[m] = np.stack([(rm[:, 2, 1] - rm[:, 1, 2]) * f, (rm[:, 0, 2] - rm[:, 2, 0]) * f,
                             (rm[:, 1, 0] - rm[:, 0, 1]) * f, w], axis=-1)
        else:
            j, k = (i + 1) % 3, (i + 2) % 3
            a = 0.5 * np.sqrt(np.maximum(1.0 + rm[:, i, i] - rm[:, j, j] - rm[:, k, k], 0.0))
            f = 0.25 / a
            out = np.empty((len(rm), 4))
            out[:, i] = a
            out[:, j] = (rm[:, j, i] + rm[:, i, j]) * f
            out[:, k] = (rm[:, k, i] + rm[:, i, k]) * f
            out[:, 3] = (rm[:, k, j] - rm[:, j, k]) * f
            q[m] = out
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:] < 0, -q, q)


def yaw_from_quaternions(q: np.ndarray) -> np.ndarray:
    """Heading (N,) rad in (-π, π] of xyzw quaternions (N, 4): the z-y-x Euler yaw, i.e. the
    direction of the body x axis projected onto the world x-y plane."""
    x, y, z, w = (q[..., i] for i in range(4))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """xyzw quaternions (N, 4) of rotations by ``yaw`` (N,) rad about z."""
    yaw = np.asarray(yaw, dtype=float)
    zeros = np.zeros_like(yaw)
    return np.stack([zeros, zeros, np.sin(0.5 * yaw), np.cos(0.5 * yaw)], axis=-1)
