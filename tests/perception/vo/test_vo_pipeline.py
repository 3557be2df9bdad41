"""VO numerics: known rigid motions are recovered, every corner of θ runs, failures are silent."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.params import VO_SPACE
from perception.vo.camera import CameraModel
from perception.vo.pipeline import (
    MIN_TRACKS,
    VOParams,
    estimate_motion,
    grid_points,
    image_motion,
    motion_to_velocity,
    run_pipeline,
)
from perception.vo.textures import floor_map

SCALE = 5e-4
DT = 1.0 / 200.0
#: Tight LK settings for accuracy checks.
PRECISE = VOParams(grid_dim=20, lk_min_eps=1e-4, lk_window=21, lk_pyramid=3,
                   lk_max_error=7.5, ransac_max_error=0.005)


def _view(context: str, pose: np.ndarray) -> np.ndarray:
    """A noise-free, blur-free camera image at world ``pose`` (3,)."""
    cam = CameraModel()
    floor = floor_map(context)
    img = cv2.warpAffine(floor.image, cam.image_to_map(floor, pose), (cam.size, cam.size),
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _move(pose: np.ndarray, velocity: np.ndarray, dt: float) -> np.ndarray:
    """The pose after body velocity ``velocity`` for ``dt`` (displacement in the start frame)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy, dyaw = np.asarray(velocity) * dt
    return pose + np.array([c * dx - s * dy, s * dx + c * dy, dyaw])


@pytest.mark.parametrize("context", ["carpet", "concrete"])
@pytest.mark.parametrize(
    "velocity",
    [
        (0.5, 0.0, 0.0),  # forward 5 px per frame
        (0.0, -0.3, 0.0),  # to the right
        (0.0, 0.0, 1.0),  # turn in place, 1.4 px at the corners
        (0.4, 0.25, -0.8),
    ],
)
def test_recovers_known_rigid_motion_within_one_percent(
    context: str, velocity: tuple[float, float, float]
) -> None:
    start = np.array([0.4, 0.05, 0.7])
    prev = _view(context, start)
    curr = _view(context, _move(start, velocity, DT))
    est = estimate_motion(prev, curr, PRECISE, SCALE, DT)
    assert est is not None
    v = np.asarray(velocity)
    lin, ang = np.linalg.norm(v[:2]), abs(v[2])
    if lin:
        assert np.linalg.norm(est[:2] - v[:2]) <= 0.01 * lin
    else:
        assert np.linalg.norm(est[:2]) <= 0.01 * ang * 0.1  # < 1 mm/s per rad/s of turn
    if ang:
        assert abs(est[2] - v[2]) <= 0.01 * ang
    else:
        assert abs(est[2]) <= 0.01 * lin  # < 0.01 rad/s per m/s


def test_image_axes_and_signs() -> None:
    """The floor sliding down the image (+v) means driving forward, sliding right (+u) means
    moving left (+y), and a +φ image rotation is a +yaw (counter-clockwise) turn."""
    shift_v = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 4.0]])
    np.testing.assert_allclose(motion_to_velocity(shift_v, SCALE, DT), [0.4, 0.0, 0.0])
    shift_u = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(motion_to_velocity(shift_u, SCALE, DT), [0.0, 0.2, 0.0],
                               atol=1e-12)
    phi = 0.01
    rot = np.array([[np.cos(phi), -np.sin(phi), 0.0], [np.sin(phi), np.cos(phi), 0.0]])
    np.testing.assert_allclose(motion_to_velocity(rot, SCALE, DT), [0.0, 0.0, phi / DT],
                               atol=1e-12)


def _corner_params(rng: np.random.Generator, count: int) -> list[dict[str, int | float]]:
    corners = rng.choice(np.array([-1.0, 1.0]), size=(count, VO_SPACE.dim))
    corners = np.vstack([corners, -np.ones(VO_SPACE.dim), np.ones(VO_SPACE.dim)])
    return [VO_SPACE.to_physical(c) for c in corners]


def test_parameter_corners_never_crash() -> None:
    cam = CameraModel()
    floor = floor_map("concrete")
    t = np.array([0.0, DT])
    pose = np.array([[0.2, 0.0, 0.0], [0.2025, 0.0, 0.004]])
    frames = cam.render(floor, t, pose, np.random.default_rng(3))
    for params in _corner_params(np.random.default_rng(0), 30):
        est = estimate_motion(frames[0], frames[1], VOParams.from_physical(params), SCALE, DT)
        assert est is None or (est.shape == (3,) and np.isfinite(est).all())


def test_zero_thresholds_give_no_observation() -> None:
    prev = _view("carpet", np.array([0.3, 0.0, 0.0]))
    curr = _view("carpet", np.array([0.3025, 0.0, 0.0]))
    no_tracks = VOParams(lk_max_error=0.0)
    assert estimate_motion(prev, curr, no_tracks, SCALE, DT) is None
    # A RANSAC threshold of 0 is clamped (no crash); exact tracks may still agree within it.
    est = estimate_motion(prev, curr, VOParams(ransac_max_error=0.0), SCALE, DT)
    assert est is None or np.isfinite(est).all()


def test_featureless_frames_yield_no_observation() -> None:
    blank = np.full((400, 400), 128, np.uint8)
    assert image_motion(blank, blank, VOParams()) is None
    assert estimate_motion(blank, blank, VOParams(), SCALE, DT) is None


def test_run_pipeline_skips_failed_pairs_and_stamps_later_frame() -> None:
    poses = [np.array([0.3 + 0.0025 * k, 0.0, 0.0]) for k in range(5)]
    frames = np.stack([_view("carpet", p) for p in poses])
    frames[2] = 128  # a blank frame: pairs (1, 2) and (2, 3) fail
    t = np.arange(5) * DT
    times, vel = run_pipeline(frames, t, VOParams(), SCALE)
    np.testing.assert_allclose(times, t[[1, 4]])
    np.testing.assert_allclose(vel[:, 0], 0.5, rtol=0.01)
    assert vel.shape == (2, 3)
    empty_t, empty_v = run_pipeline(np.full((3, 400, 400), 90, np.uint8), t[:3], VOParams(), SCALE)
    assert empty_t.shape == (0,) and empty_v.shape == (0, 3)


def test_params_from_physical_validates() -> None:
    carpet = {"grid_dim": 20, "lk_min_eps": 0.283, "lk_window": 21, "lk_pyramid": 3,
              "lk_max_error": 5.0, "ransac_max_error": 0.01}
    p = VOParams.from_physical(carpet)
    assert p.grid_dim == 20 and isinstance(p.grid_dim, int)
    assert p.ransac_threshold_px(400) == pytest.approx(4.0)
    assert VOParams(ransac_max_error=0.0).ransac_threshold_px(400) > 0
    with pytest.raises(ValueError, match="lk_window"):
        VOParams.from_physical({**carpet, "lk_window": 50})
    with pytest.raises(ValueError, match="missing"):
        VOParams.from_physical({"grid_dim": 20})


def test_grid_is_regular_inset_and_cached() -> None:
    pts = grid_points(400, 400, 5)
    assert pts.shape == (25, 1, 2) and pts.dtype == np.float32
    assert pts[..., 0].min() == pytest.approx(39.9) and pts[..., 0].max() == pytest.approx(359.1)
    assert grid_points(400, 400, 5) is pts
    assert MIN_TRACKS <= 25
