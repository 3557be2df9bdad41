"""Laser odometry by scan-to-scan registration (paper Sec. IV-B, parameters of Table I).

Per lidar, each scan is registered to the previous scan *of the same lidar* (100 ms earlier):

1. **Voxel filter** — the sensor-frame points (z = 0, as 3-D points for Open3D) are reduced with
   ``voxel_down_sample(voxel_width)``: one centroid per occupied voxel.
2. **ICP** — Open3D point-to-point ``registration_icp`` from the newer scan (source) onto the
   older one (target), ``max_correspondence_distance = icp_max_corr_dist`` (clamped to
   :data:`MIN_CORR_DIST` so that 0 never crashes) and at most ``icp_max_iterations`` iterations.
   The initial guess is the latest accepted velocity of either lidar, if it is at most
   :data:`PRIOR_MAX_AGE` old (a constant-velocity prior, as scan matchers use): without it,
   ICP from identity falls short of the 0.1 rad between scans of a 1 rad/s turn whenever the
   correspondence distance or the iteration budget is small, and reports a systematically too
   small rotation that the AKF cannot tell from a good observation.
3. **Sample-consensus correspondence rejector**, in the spirit of PCL's
   ``CorrespondenceRejectorSampleConsensus``: over ICP's final correspondences, draw
   ``ransac_iterations`` 2-point rigid models (vectorised), keep the largest set of
   correspondences within ``ransac_inlier_threshold`` of their model, and refit the rigid
   transform on those inliers (2-D Kabsch).
4. **Acceptance** — the registration is rejected (no observation) when there are fewer than
   :data:`MIN_INLIERS` inliers or fewer than :data:`MIN_INLIER_FRACTION` of the source points,
   or when the inlier RMSE after the refit is above ``icp_max_error``.
5. **Velocity** — the sensor-frame displacement ``T_s`` (newer scan -> older scan frame) becomes
   the robot's body displacement ``T_b = M T_s M⁻¹`` for a lidar mounted at ``M`` on the robot,
   and ``[vx, vy, ω] = [R(-Δθ/2) Δp / Δt, Δθ / Δt]`` with the scan interval ``Δt``: the midpoint
   heading convention of :func:`perception.mocap.body_velocity_from_poses`, so truth and
   observation are the same finite difference.

Each observation is stamped with the later scan's time (its start, see the backend).

**Known systematic error: voxel-grid locking.** Both scans are voxel filtered on a grid fixed in
their own sensor frame (Open3D anchors it at the cloud's bounding box, which barely moves), as
the paper's pipeline does. Along a wall parallel to the motion the centroids then stay put, and
point-to-point ICP is pulled towards zero motion: at 0.2 m voxels a 0.5 m/s drive reads about
0.2 m/s. The error is smooth, so the AKF (and APE, SOL, AOL) cannot see it; it is the main
reason APE misorders large-voxel trials. Registering onto the unfiltered previous scan removes
it, but also removes the standing-still/moving contrast that makes the error thresholds matter.

Everything here is numerics: no recordings, no rooms, no files. Transforms are 2-D homogeneous
(3, 3) matrices.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d

#: Smallest ICP correspondence distance (m); Table I's range starts at 0, which Open3D rejects.
MIN_CORR_DIST = 1e-3
#: A registration needs at least this many rejector inliers...
MIN_INLIERS = 20
#: ...and at least this fraction of the (voxel-filtered) source points as inliers.
MIN_INLIER_FRACTION = 0.25
#: Oldest accepted velocity (s) still used as the ICP initial guess.
PRIOR_MAX_AGE = 0.25

_REG = o3d.pipelines.registration
_P2P = _REG.TransformationEstimationPointToPoint(False)


@dataclass(frozen=True)
class LOParams:
    """The six LO parameters of Table I in physical units (m, iterations)."""

    voxel_width: float
    icp_max_iterations: int
    icp_max_corr_dist: float
    icp_max_error: float
    ransac_iterations: int
    ransac_inlier_threshold: float

    @classmethod
    def from_mapping(cls, params: Mapping[str, float | int]) -> LOParams:
        """From ``LO_SPACE.to_physical`` output (extra keys are an error)."""
        names = cls.__dataclass_fields__.keys()
        unknown = sorted(set(params) - set(names))
        missing = sorted(set(names) - set(params))
        if unknown or missing:
            raise ValueError(f"LO parameters: missing {missing}, unknown {unknown}")
        return cls(
            voxel_width=float(params["voxel_width"]),
            icp_max_iterations=int(params["icp_max_iterations"]),
            icp_max_corr_dist=float(params["icp_max_corr_dist"]),
            icp_max_error=float(params["icp_max_error"]),
            ransac_iterations=int(params["ransac_iterations"]),
            ransac_inlier_threshold=float(params["ransac_inlier_threshold"]),
        )


@dataclass(frozen=True)
class Registration:
    """Outcome of registering a source scan onto a target scan.

    ``transform`` (3, 3) maps source-frame points into the target frame; ``rmse`` (m) is over the
    rejector's inliers after the refit; ``reason`` is '' when ``ok``, else why it was rejected.
    """

    ok: bool
    transform: np.ndarray
    rmse: float
    correspondences: int
    inliers: int
    reason: str = ""


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    """2-D homogeneous transform (3, 3) of a rotation by ``yaw`` then translation ``(x, y)``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def se2_params(T: np.ndarray) -> tuple[float, float, float]:
    """``(x, y, yaw)`` of a (3, 3) transform."""
    return float(T[0, 2]), float(T[1, 2]), math.atan2(T[1, 0], T[0, 0])


def points_from_ranges(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Sensor-frame points (N, 2) of one scan's finite ``ranges`` (beams,) at ``angles``."""
    r = np.asarray(ranges, dtype=float)
    ok = np.isfinite(r)
    return np.column_stack([r[ok] * np.cos(angles[ok]), r[ok] * np.sin(angles[ok])])


def voxel_filter(points: np.ndarray, voxel_width: float) -> o3d.geometry.PointCloud:
    """Open3D cloud (z = 0) of ``points`` (N, 2) reduced to one centroid per voxel (m)."""
    xyz = np.zeros((len(points), 3))
    xyz[:, :2] = points
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    return cloud.voxel_down_sample(float(voxel_width)) if len(points) else cloud


def rigid_fit_2d(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform (3, 3) with ``dst ≈ R src + t`` (2-D Kabsch/Umeyama)."""
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    # For 2-D, the optimal angle has a closed form from the cross-covariance.
    sxx, sxy = np.dot(a[:, 0], b[:, 0]), np.dot(a[:, 0], b[:, 1])
    syx, syy = np.dot(a[:, 1], b[:, 0]), np.dot(a[:, 1], b[:, 1])
    yaw = math.atan2(sxy - syx, sxx + syy)
    c, s = math.cos(yaw), math.sin(yaw)
    t = md - np.array([c * ms[0] - s * ms[1], s * ms[0] + c * ms[1]])
    return se2(float(t[0]), float(t[1]), yaw)


def sample_consensus(
    src: np.ndarray,
    dst: np.ndarray,
    iterations: int,
    threshold: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Inlier mask (N,) of correspondences ``src[i] -> dst[i]`` (N, 2) under the best of
    ``iterations`` 2-point rigid models: the one with most residuals within ``threshold`` (m)."""
    n = len(src)
    if n < 2 or iterations < 1:
        return np.zeros(n, dtype=bool)
    i0 = rng.integers(0, n, size=iterations)
    i1 = (i0 + rng.integers(1, n, size=iterations)) % n  # a distinct second point
    ds, dq = src[i1] - src[i0], dst[i1] - dst[i0]
    yaw = np.arctan2(ds[:, 0] * dq[:, 1] - ds[:, 1] * dq[:, 0], np.sum(ds * dq, axis=1))
    c, s = np.cos(yaw), np.sin(yaw)
    ms, md = 0.5 * (src[i0] + src[i1]), 0.5 * (dst[i0] + dst[i1])
    tx = md[:, 0] - (c * ms[:, 0] - s * ms[:, 1])
    ty = md[:, 1] - (s * ms[:, 0] + c * ms[:, 1])
    # Residuals of every correspondence under every model, (iterations, N).
    ex = c[:, None] * src[None, :, 0] - s[:, None] * src[None, :, 1] + tx[:, None] - dst[None, :, 0]
    ey = s[:, None] * src[None, :, 0] + c[:, None] * src[None, :, 1] + ty[:, None] - dst[None, :, 1]
    inside = ex * ex + ey * ey <= threshold * threshold
    degenerate = np.sum(ds * ds, axis=1) < 1e-12
    counts = np.where(degenerate, -1, inside.sum(axis=1))
    return inside[int(np.argmax(counts))]


def register(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    params: LOParams,
    rng: np.random.Generator,
    init: np.ndarray | None = None,
) -> Registration:
    """Register voxel-filtered ``source`` onto ``target`` (ICP, rejector, acceptance tests).

    ``init`` (3, 3) is the initial source -> target guess (identity when None).
    """
    guess = np.eye(3) if init is None else init
    n_src = len(source.points)
    if n_src < MIN_INLIERS or len(target.points) < MIN_INLIERS:
        return Registration(False, guess, math.inf, 0, 0, "too few points")
    init4 = np.eye(4)
    init4[:2, :2], init4[:2, 3] = guess[:2, :2], guess[:2, 2]
    result = _REG.registration_icp(
        source,
        target,
        max(params.icp_max_corr_dist, MIN_CORR_DIST),
        init4,
        _P2P,
        _REG.ICPConvergenceCriteria(max_iteration=int(params.icp_max_iterations)),
    )
    corr = np.asarray(result.correspondence_set)
    icp = np.eye(3)
    icp[:2, :2], icp[:2, 2] = result.transformation[:2, :2], result.transformation[:2, 3]
    if len(corr) < MIN_INLIERS:
        return Registration(False, icp, math.inf, len(corr), 0, "too few correspondences")
    src = np.asarray(source.points)[corr[:, 0], :2]
    dst = np.asarray(target.points)[corr[:, 1], :2]
    inliers = sample_consensus(
        src, dst, params.ransac_iterations, params.ransac_inlier_threshold, rng
    )
    count = int(inliers.sum())
    if count < max(MIN_INLIERS, MIN_INLIER_FRACTION * n_src):
        return Registration(False, icp, math.inf, len(corr), count, "too few inliers")
    T = rigid_fit_2d(src[inliers], dst[inliers])
    res = src[inliers] @ T[:2, :2].T + T[:2, 2] - dst[inliers]
    rmse = float(np.sqrt(np.mean(np.sum(res * res, axis=1))))
    if not rmse <= params.icp_max_error:
        return Registration(False, T, rmse, len(corr), count, "inlier RMSE above icp_max_error")
    return Registration(True, T, rmse, len(corr), count)


def body_displacement(sensor_motion: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """Robot displacement ``M T_s M⁻¹`` (3, 3) from a lidar's displacement ``T_s`` (3, 3) (the
    newer sensor pose in the older sensor frame) for a lidar at ``mount`` (3, 3) on the robot."""
    return mount @ sensor_motion @ np.linalg.inv(mount)


def velocity_from_displacement(body_motion: np.ndarray, dt: float) -> np.ndarray:
    """Body velocity ``[vx, vy, ω]`` (3,) of a body displacement (3, 3) over ``dt`` s, rotated
    into the midpoint heading (as the motion-capture truth is)."""
    x, y, yaw = se2_params(body_motion)
    c, s = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return np.array([c * x + s * y, -s * x + c * y, yaw]) / dt


def displacement_from_velocity(velocity: np.ndarray, dt: float) -> np.ndarray:
    """Inverse of :func:`velocity_from_displacement`: body displacement (3, 3) over ``dt`` s."""
    vx, vy, w = (float(v) for v in velocity)
    yaw = w * dt
    c, s = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return se2((c * vx - s * vy) * dt, (s * vx + c * vy) * dt, yaw)


def run_pipeline(
    times: np.ndarray,
    scans: Sequence[np.ndarray],
    lidar: np.ndarray,
    mounts: Sequence[tuple[float, float, float]],
    params: LOParams | Mapping[str, float | int],
    seed: int = 0,
    motion_prior: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Laser odometry over a time-ordered scan log.

    ``times`` (S,) scan stamps (s); ``scans`` S sensor-frame point arrays (N_i, 2); ``lidar``
    (S,) index into ``mounts``, each ``(x, y, yaw)`` of a lidar on the robot (m, m, rad).
    Returns ``(times (M,), velocities (M, 3))``: one body velocity ``[vx, vy, ω]`` (m/s, m/s,
    rad/s) per accepted registration, stamped with the later scan's time. ``seed`` drives the
    rejector's sampling, so a replay is deterministic.
    """
    p = params if isinstance(params, LOParams) else LOParams.from_mapping(params)
    times = np.asarray(times, dtype=float)
    lidar = np.asarray(lidar, dtype=int)
    mount_tf = [se2(*m) for m in mounts]
    mount_inv = [np.linalg.inv(m) for m in mount_tf]
    previous: dict[int, tuple[float, o3d.geometry.PointCloud]] = {}
    prior_t, prior_v = -math.inf, np.zeros(3)
    out_t: list[float] = []
    out_v: list[np.ndarray] = []
    for k in range(len(times)):
        i, t = int(lidar[k]), float(times[k])
        cloud = voxel_filter(scans[k], p.voxel_width)
        last = previous.get(i)
        previous[i] = (t, cloud)
        if last is None:
            continue
        dt = t - last[0]
        if not dt > 0:
            continue
        init = None
        if motion_prior and t - prior_t <= PRIOR_MAX_AGE + 1e-9:
            init = mount_inv[i] @ displacement_from_velocity(prior_v, dt) @ mount_tf[i]
        reg = register(cloud, last[1], p, np.random.default_rng([seed, k]), init)
        if not reg.ok:
            continue
        v = velocity_from_displacement(body_displacement(reg.transform, mount_tf[i]), dt)
        out_t.append(t)
        out_v.append(v)
        prior_t, prior_v = t, v
    if not out_t:
        return np.zeros(0), np.zeros((0, 3))
    return np.asarray(out_t), np.asarray(out_v)
