"""Recorded executions: sensor data plus motion-capture poses, replayable for many θ.

A recording is what a robot logs once and a tuner replays through the pipeline for every
parameter set (Sec. IV-D executions are open loop, so the sensor data does not depend on θ).

On disk a recording is one compressed NumPy archive (``.npz``, ``np.savez_compressed``) with:

* ``sensor_t`` (F,) float64 — sensor sample times in seconds from the start of the execution;
* ``sensor__<name>`` — each array of the sensor payload, e.g. ``sensor__frames`` (F, H, W) uint8
  for a camera, ``sensor__ranges`` (F, beams) float32 for lidars;
* ``mocap_t`` (M,) float64 and ``mocap_pose`` (M, 3) float64 — motion-capture poses
  ``[x, y, yaw]`` (m, m, rad) in the world frame, or empty arrays when there is no ground truth;
* ``meta`` — a 0-d unicode array holding a JSON object: ``kind`` ('vo' | 'lo'), ``context``,
  ``format`` (currently 1) and the sensor's calibration (camera scale, lidar mounts, ...).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Recording:
    """One execution's sensor log. ``mocap_*`` are None when there is no ground truth."""

    kind: str
    context: str
    sensor_t: np.ndarray
    sensor: dict[str, np.ndarray]
    mocap_t: np.ndarray | None = None
    mocap_pose: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def has_ground_truth(self) -> bool:
        return self.mocap_t is not None and len(self.mocap_t) > 1

    @property
    def duration(self) -> float:
        return float(self.sensor_t[-1] - self.sensor_t[0]) if len(self.sensor_t) else 0.0

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = {"kind": self.kind, "context": self.context, "format": FORMAT_VERSION, **self.meta}
        arrays = {f"sensor__{k}": v for k, v in self.sensor.items()}
        empty = np.zeros((0,))
        np.savez_compressed(
            path,
            sensor_t=self.sensor_t,
            mocap_t=self.mocap_t if self.mocap_t is not None else empty,
            mocap_pose=self.mocap_pose if self.mocap_pose is not None else np.zeros((0, 3)),
            meta=np.array(json.dumps(meta)),
            **arrays,
        )
        return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> Recording:
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                sensor = {k[len("sensor__") :]: z[k] for k in z.files if k.startswith("sensor__")}
                mocap_t, mocap_pose = z["mocap_t"], z["mocap_pose"]
                sensor_t = z["sensor_t"]
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not an apetune recording ({exc})") from None
        if meta.get("format") != FORMAT_VERSION:
            raise ValueError(f"{path}: unsupported recording format {meta.get('format')!r}")
        kind, context = meta.pop("kind"), meta.pop("context")
        meta.pop("format")
        has_gt = len(mocap_t) > 1
        return cls(
            kind=kind,
            context=context,
            sensor_t=sensor_t,
            sensor=sensor,
            mocap_t=mocap_t if has_gt else None,
            mocap_pose=mocap_pose if has_gt else None,
            meta=meta,
        )
