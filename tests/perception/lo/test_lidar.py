"""The simulated URG-04LX: geometry, timing, ray casting, noise, out-of-range and motion skew."""

from __future__ import annotations

import math

import numpy as np
import pytest

from perception.lo.lidar import (
    DEFAULT_MOUNTS,
    URG_04LX,
    LidarMount,
    cast_rays,
    simulate_scans,
)
from perception.lo.rooms import Room, make_room


def _static(duration: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(duration / 0.005) + 1) * 0.005
    return t, np.zeros((len(t), 3))


def test_urg_04lx_geometry_and_timing() -> None:
    m = URG_04LX
    assert m.beams == 682
    assert math.degrees(m.fov) == pytest.approx(239.65, abs=0.5)
    assert m.angles()[0] == pytest.approx(-m.angles()[-1])
    assert m.sweep_duration == pytest.approx(0.0666, abs=1e-3)
    assert (m.range_min, m.range_max) == (0.02, 5.6)
    assert 1.0 / m.scan_period == pytest.approx(10.0)


def test_cast_rays_hits_segments_and_circles_analytically() -> None:
    room = Room(
        "probe",
        segments=np.array([[[2.0, -3.0], [2.0, 3.0]]]),
        circles=np.array([[0.0, -1.0, 0.25]]),
    )
    origins = np.zeros((4, 2))
    dirs = np.array([[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)]])
    d = cast_rays(origins, dirs, room)
    assert d[0] == pytest.approx(2.0)
    assert d[1] == pytest.approx(0.75)
    assert math.isinf(d[2])
    assert d[3] == pytest.approx(2.0 * math.sqrt(2.0))


def test_static_scans_interleave_at_20_hz_with_10_mm_noise() -> None:
    room = make_room("clear")
    t, pose = _static(1.0)
    scan_t, lidar, ranges = simulate_scans(room, t, pose, np.random.default_rng(0))
    assert ranges.dtype == np.float32 and ranges.shape == (len(scan_t), 682)
    assert np.all(np.diff(scan_t) > 0)
    np.testing.assert_allclose(np.diff(scan_t), 0.05, atol=1e-9)  # front/back half a period apart
    assert set(lidar.tolist()) == {0, 1} and lidar[0] == 0 and scan_t[0] == 0.0
    front = ranges[lidar == 0].astype(float)
    spread = np.nanstd(front, axis=0)  # the same beams of a static scene: pure range noise
    assert np.nanmedian(spread) == pytest.approx(0.01, rel=0.3)


def test_out_of_range_beams_are_nan() -> None:
    far = Room("far", segments=np.array([[[8.0, -50.0], [8.0, 50.0]]]), circles=np.zeros((0, 3)))
    t, pose = _static(0.2)
    mount = (LidarMount("front", 0.0, 0.0, 0.0, 0.0),)
    _, _, ranges = simulate_scans(far, t, pose, np.random.default_rng(1), mounts=mount)
    angles = URG_04LX.angles()
    dist = 8.0 / np.cos(angles)
    beyond = (np.abs(angles) > math.pi / 2) | (dist > 5.6 + 0.05)
    assert np.isnan(ranges[:, beyond]).all()
    assert np.isnan(ranges).all()  # the wall at 8 m is beyond 5.6 m everywhere


def test_motion_skews_each_beam_by_its_own_time() -> None:
    """While moving forward at constant speed, beam i sees the wall from the pose at its own
    time: a wall ahead reads nearer and nearer across the sweep."""
    wall = Room("wall", segments=np.array([[[3.0, -30.0], [3.0, 30.0]]]), circles=np.zeros((0, 3)))
    t = np.arange(101) * 0.005
    speed = 0.5
    pose = np.column_stack([speed * t, np.zeros_like(t), np.zeros_like(t)])
    mount = (LidarMount("front", 0.0, 0.0, 0.0, 0.0),)
    model = URG_04LX
    scan_t, _, ranges = simulate_scans(
        wall, t, pose, np.random.default_rng(2), model=model, mounts=mount
    )
    angles = model.angles()
    ahead = np.abs(angles) < math.radians(30)
    x_hit = ranges[0].astype(float) * np.cos(angles)  # forward distance to the wall per beam
    beam_t = scan_t[0] + model.beam_offsets()
    expected = 3.0 - speed * beam_t
    np.testing.assert_allclose(x_hit[ahead], expected[ahead], atol=0.05)
    # A linear fit over the forward beams recovers the speed from the skew alone.
    slope = np.polyfit(beam_t[ahead], x_hit[ahead], 1)[0]
    assert slope == pytest.approx(-speed, abs=0.1)


def test_default_mounts_front_and_back() -> None:
    front, back = DEFAULT_MOUNTS
    assert front.x > 0 > back.x
    assert back.yaw == pytest.approx(math.pi) and front.yaw == 0.0
    assert back.phase - front.phase == pytest.approx(0.05)


def test_clutter_cones_stay_off_the_path() -> None:
    room = make_room("clutter")
    assert len(room.circles) >= 10
    np.testing.assert_allclose(room.circles[:, 2], 0.15)
    cx, cy = room.circles[:, 0], room.circles[:, 1]
    to_path = np.hypot(cx - np.clip(cx, 0.0, 1.0), cy)
    assert to_path.min() > 0.6
    assert np.array_equal(room.circles, make_room("clutter").circles)  # fixed seed
    assert len(make_room("clear").circles) == 0


def test_bad_context_raises() -> None:
    with pytest.raises(ValueError, match="unknown LO context 'x'; choose clear or clutter"):
        make_room("x")
