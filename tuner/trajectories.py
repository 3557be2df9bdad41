"""A parameter set's trajectories as TUM files, to check with ``evo_ape``/``evo_traj``.

For every recording an odometry system (:class:`tuner.odometry.OdometrySystem`) replays,
:func:`export_trajectories` writes, with the parameters given (a campaign's best):

* ``execution-NNN.filter.tum`` — the AKF's estimate: its posterior body velocity on the filter
  clock (the state the APE of Eq. 10 is the covariance of), integrated into poses;
* ``execution-NNN.odometry.tum`` — the pipeline's own odometry: its body-velocity
  observations integrated into poses;
* ``execution-NNN.truth.tum`` — the recording's motion capture, when it has one.

Velocities become poses by :meth:`tuner.formats.VelocityTrack.to_trajectory` (each velocity
is the motion over the interval ending at its stamp, midpoint rule), from the origin facing +x,
so compare with alignment (``evo_ape tum truth.tum filter.tum -a``). Times are the bag's clock
(``meta['t0']`` of an imported recording plus the recording's time, s), so the files associate
with the bag's own ground truth; a simulated recording starts at 0 s. NNN is the recording's
position in the pool (for ``--recordings DIR``: the files sorted by name).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.akf import FilterTrace
from perception.odometry import filter_recordings
from perception.recording import Recording
from tuner.formats import Trajectory, VelocityTrack, write_tum
from tuner.odometry import OdometrySystem

#: What each execution's files hold, by suffix (the module docstring explains them).
KINDS: tuple[str, ...] = ("filter", "odometry", "truth")


def filter_trajectory(t: np.ndarray, x: np.ndarray, t0: float = 0.0) -> Trajectory:
    """The filter's posterior velocities ``x`` (T, 3|6) on the clock ``t`` (T,) s as poses at
    ``t0 + t``: ``x[k]`` is the velocity over ``[t[k-1], t[k]]``."""
    t = np.asarray(t, dtype=float)
    return VelocityTrack(t0 + t[1:], np.asarray(x, dtype=float)[1:]).to_trajectory(t0 + t[0])


def odometry_trajectory(
    times: np.ndarray, values: np.ndarray, start: float, t0: float = 0.0
) -> Trajectory:
    """A pipeline's observations (times (M,) s, body velocities (M, 3|6)) as poses from
    ``start`` s on (observations at or before it, or not finite, are left out)."""
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float).reshape(len(times), -1)
    keep = (times > start) & np.isfinite(values).all(axis=1)
    if not keep.any():
        return Trajectory.from_planar(np.array([t0 + start]), np.zeros((1, 3)))
    return VelocityTrack(t0 + times[keep], values[keep]).to_trajectory(t0 + start)


def truth_trajectory(rec: Recording, t0: float = 0.0) -> Trajectory | None:
    """The recording's motion capture (planar poses) at ``t0 + mocap_t``, or None."""
    if not rec.has_ground_truth:
        return None
    return Trajectory.from_planar(t0 + rec.mocap_t, rec.mocap_pose)  # type: ignore[operator]


def export_trajectories(
    system: OdometrySystem,
    params: dict[str, int | float],
    folder: str | Path,
    label: str = "",
) -> list[Path]:
    """Write the TUM files of every recording ``system`` holds, replayed with ``params``
    (physical units), into ``folder`` (created); returns the paths written. ``label`` goes
    into each file's comment line (e.g. which campaign's best trial). ValueError when the
    system holds no recordings; OSError when the folder cannot be written."""
    recs = list(system.recordings or [])
    if not recs:
        raise ValueError(f"{system.name}/{system.context} holds no recordings to export")
    system.space.to_theta(params)  # names and ranges, or ValueError
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t, trace = filter_recordings(system.backend, recs, params, system.akf)
    written: list[Path] = []
    for i, rec in enumerate(recs):
        t0 = float(rec.meta.get("t0", 0.0))
        source = rec.meta.get("source", {})
        about = (f"{label}; " if label else "") + (
            f"{system.name}/{system.context} execution {i}"
            + (f" (bag {source['bag']})" if isinstance(source, dict) and "bag" in source else "")
            + f"; params {params}")
        tracks = {
            "filter": _clipped_filter(t, trace, i, rec, t0),
            "odometry": odometry_trajectory(*system.backend.observe(rec, params),
                                            start=float(rec.sensor_t[0]), t0=t0),
            "truth": truth_trajectory(rec, t0),
        }
        for kind in KINDS:
            track = tracks[kind]
            if track is not None:
                path = folder / f"execution-{i:03d}.{kind}.tum"
                written.append(write_tum(path, track, comment=f"{kind}: {about}"))
    return written


def _clipped_filter(
    t: np.ndarray, trace: FilterTrace, i: int, rec: Recording, t0: float
) -> Trajectory:
    # The clock covers the longest recording of the batch; past its own end a shorter
    # recording's filter only predicts, so its estimate stops where its data does.
    keep = t <= rec.duration + 1e-9
    return filter_trajectory(t[keep], trace.x[i, keep], t0)
