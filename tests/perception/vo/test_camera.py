"""Floor textures and the downward camera: geometry, noise, blur, brightness, contexts."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from perception.trajectory import MotionProfile
from perception.vo.camera import FPS, IMAGE_SIZE, SCALE_M_PER_PX, CameraModel
from perception.vo.textures import CONTEXTS, MAP_EXTENT_M, floor_map


def _sharpness(img: np.ndarray) -> float:
    return float(cv2.Laplacian(img.astype(np.float32), cv2.CV_32F).var())


def test_bad_context_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="unknown VO context 'x'; choose carpet or concrete"):
        floor_map("x")


@pytest.mark.parametrize("context", CONTEXTS)
def test_floor_maps_cover_the_run_and_are_cached(context: str) -> None:
    floor = floor_map(context)
    assert floor_map(context) is floor
    rows, cols = floor.image.shape
    assert floor.image.dtype == np.float32 and not floor.image.flags.writeable
    assert cols * floor.scale > 1.3 and rows * floor.scale > 0.3
    x0, x1, y0, y1 = MAP_EXTENT_M
    # The paper's run: 1 m forward, then a turn with the field of view's corners 0.14 m out.
    assert x0 < -0.15 and x1 > 1.15 and y0 < -0.15 and y1 > 0.15
    assert floor.image.min() >= 0.0 and floor.image.max() <= 255.0


def test_carpet_has_more_texture_than_concrete() -> None:
    crop = np.s_[600:1000, 700:1100]
    carpet = _sharpness(floor_map("carpet").image[crop])
    concrete = _sharpness(floor_map("concrete").image[crop])
    assert carpet > 20 * concrete


def test_image_to_map_follows_the_documented_axes() -> None:
    cam = CameraModel()
    floor = floor_map("carpet")
    pose = np.array([0.5, 0.1, np.pi / 2])  # facing +y
    m = cam.image_to_map(floor, pose)
    c = cam.centre

    def world(u: float, v: float) -> np.ndarray:
        col, row = m @ np.array([u, v, 1.0])
        return np.asarray(floor.origin) + floor.scale * np.array([col, row])

    np.testing.assert_allclose(world(c, c), pose[:2], atol=1e-12)
    # 10 px up the image is 5 mm ahead (+y in the world); 10 px right is the robot's right (+x).
    np.testing.assert_allclose(world(c, c - 10), pose[:2] + [0.0, 0.005], atol=1e-12)
    np.testing.assert_allclose(world(c + 10, c), pose[:2] + [0.005, 0.0], atol=1e-12)


def test_render_shape_noise_brightness_and_determinism() -> None:
    cam = CameraModel()
    floor = floor_map("concrete")
    t = np.arange(40) / FPS
    pose = np.tile([0.3, 0.0, 0.0], (40, 1))  # standing still
    frames = cam.render(floor, t, pose, np.random.default_rng(1))
    assert frames.shape == (40, IMAGE_SIZE, IMAGE_SIZE) and frames.dtype == np.uint8
    again = cam.render(floor, t, pose, np.random.default_rng(1))
    np.testing.assert_array_equal(frames, again)
    # Pixel noise: consecutive frames of a still scene differ by about σ√2 after the gain.
    diff = frames[1].astype(float) - frames[0].astype(float)
    assert 1.5 < np.std(diff - diff.mean()) < 4.5
    # Brightness: flicker alternates frame to frame, so means differ beyond the noise's 0.01.
    means = frames.reshape(40, -1).mean(axis=1)
    assert np.std(means) > 0.2


def test_motion_blur_grows_with_speed() -> None:
    cam = CameraModel(noise_std=0.0, drift=0.0, flicker=0.0, jitter=0.0)
    floor = floor_map("carpet")
    t = np.array([0.0, 1.0 / FPS])
    still = cam.render(floor, t, np.array([[0.3, 0.0, 0.0], [0.3, 0.0, 0.0]]),
                       np.random.default_rng(0))
    fast = cam.render(floor, t, np.array([[0.3, 0.0, 0.0], [0.3075, 0.0, 0.0]]),  # 1.5 m/s
                      np.random.default_rng(0))
    assert _sharpness(fast[1]) < 0.9 * _sharpness(still[1])


def test_meta_documents_the_scale() -> None:
    meta = CameraModel().meta()
    assert meta["scale_m_per_px"] == SCALE_M_PER_PX == 5e-4
    assert meta["fps"] == 200.0 and meta["image_size"] == 400
    assert pytest.approx(0.2) == IMAGE_SIZE * SCALE_M_PER_PX
    assert MotionProfile().time_grid(1.0 / FPS).size == 1229


def test_camera_shake_raises_lk_error_only_while_moving() -> None:
    # 0.5 m/s forward (5 px per frame) against standing still, on carpet, with and without the
    # shake: LK's residual grows with the shake while moving and not at all while standing.
    floor = floor_map("carpet")
    t = np.arange(12) / FPS
    still = np.tile([0.3, 0.0, 0.0], (12, 1))
    moving = still.copy()
    moving[:, 1] += 0.5 * t

    def median_lk_error(cam: CameraModel, pose: np.ndarray) -> float:
        frames = cam.render(floor, t, pose, np.random.default_rng(3))
        g = np.linspace(60, IMAGE_SIZE - 60, 6)
        pts = np.array([[x, y] for x in g for y in g], np.float32)[:, None]
        errs = []
        for a, b in itertools.pairwise(frames):
            _, status, err = cv2.calcOpticalFlowPyrLK(a, b, pts, None, winSize=(21, 21),
                                                      maxLevel=3)
            errs.append(np.median(err[status.ravel() == 1]))
        return float(np.median(errs))

    shaky, steady = CameraModel(), CameraModel(shake_px_per_mps=0.0)
    assert shaky.shake_px_per_mps > 0
    standing = median_lk_error(shaky, still)
    assert standing == pytest.approx(median_lk_error(steady, still), 0.05)
    assert median_lk_error(shaky, moving) > 1.3 * median_lk_error(steady, moving)
    assert median_lk_error(shaky, moving) > 1.3 * standing
