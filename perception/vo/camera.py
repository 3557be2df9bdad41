"""Simulated downward-facing camera (paper Sec. IV-B): 400×400 grey frames at 200 frames/s.

Geometry. The camera sits at the robot centre looking straight down, with its optical axis
through the centre of rotation, so a turn in place rotates the image about its centre
``c = ((W-1)/2, (H-1)/2)``. Image axes: ``u`` (column) points to the robot's right (-y_body),
``v`` (row) points backwards (-x_body); the top of the image is the robot's front. A floor point
at body coordinates ``(bx, by)`` (m) appears at pixel

    u = c_u - by / scale,    v = c_v - bx / scale,

with ``scale`` = :data:`SCALE_M_PER_PX` = 0.5 mm/px, so a frame sees 0.2 m × 0.2 m of floor.
At 0.5 m/s the floor moves 5 px per frame; at 1 rad/s a corner moves 1.4 px per frame.

Image formation, per frame at time ``t_k`` (the end of the exposure):

* optics: the floor map is blurred once by the lens and pixel integration (Gaussian, σ = 0.7
  px). Besides realism this removes texture near the pixel Nyquist limit, which bilinear
  resampling at 1:1 would otherwise turn into a moiré that changes with the yaw angle (LK
  errors rose by 85 % during turns without it, a renderer artefact, not physics);
* the floor map is warped with the robot's true pose (``cv2.warpAffine``, bilinear, mirrored
  beyond the map); poses inside the exposure are interpolated linearly between frames;
* motion blur: the exposure (1 ms, "low exposure with high-intensity lighting") is the mean
  of 3 sub-frame warps spread over it, so the blur grows with speed (1 px at 0.5 m/s); when
  the image moves less than 0.1 px during the exposure a single warp is used. Either way the
  image's effective time is ``t_k - exposure / 2``, the same for every frame, so frame-to-frame
  displacements are unbiased;
* camera shake: the paper's robot rolls on mecanum wheels, whose rollers shake the camera
  harder the faster the wheels turn. Each exposure adds a random streak (2-D Gaussian, std
  ``shake_px_per_mps`` = 3 px per m/s of wheel speed ``|v| + 0.3 m × |ω|``, i.e. 1.5 px at
  0.5 m/s, 0.9 px at 1 rad/s; about a 0.7° tilt vibration at 100 Hz seen through a 1 ms
  exposure), centred on the pose so that it blurs without displacing, sampled with up to 8
  sub-frames. Unlike the motion blur, which is the same in consecutive frames at constant
  speed, the shake differs from frame to frame, so it breaks LK's brightness constancy only
  while the robot moves: on carpet (``python benchmarks/bench_vo_lk_error.py``: 10×10 grid,
  21 px window, 3 levels) the median LK error is 1.6 standing, 4.0 driving and 2.3 turning
  (1.6 / 1.6 / 2.0 without shake), so strict ``lk_max_error`` settings cut out while moving
  and pass while standing — the phenomenon the paper blames for AOL's failure on the real
  robot (Sec. V-B). On smooth concrete the same shake changes the error little (1.6 / 1.7 / 1.6);
* lighting fixed to the robot (the paper's "high-intensity lighting under the robot"): the
  image darkens towards the corners (vignetting, 25 % at the corners), and on a glossy floor
  (``FloorMap.gloss``) the two lights beside the lens show as broad specular highlights. Both
  stay put in the image while the floor moves under them, so they break LK's brightness
  constancy in proportion to the motion (slightly: see the shake above for what dominates);
* brightness: gain ``1 + drift + flicker + jitter`` — a slow drift (±3 % over seconds), 100 Hz
  light flicker sampled at 200 frames/s (alternating ±0.5 % between frames) and 0.3 % jitter;
* pixel noise: additive Gaussian, σ = 2 grey levels (drawn from a per-recording bank of noise
  images at random offsets, cycled so consecutive frames never share one, for speed);
* rounding and saturation to uint8.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from perception.vo.textures import CONTEXTS, FloorMap, floor_map

SCALE_M_PER_PX = 5e-4
IMAGE_SIZE = 400
FPS = 200.0

#: Noise images drawn per recording; frame k uses image k mod this at a random offset.
_NOISE_BANK = 8


@dataclass(frozen=True)
class CameraModel:
    """Camera intrinsics and image-formation settings (units in the field names' comments)."""

    size: int = IMAGE_SIZE  # px, square frames
    scale_m_per_px: float = SCALE_M_PER_PX  # m of floor per pixel
    fps: float = FPS  # frames/s
    exposure_s: float = 1e-3  # s
    blur_subframes: int = 3  # warps averaged over the exposure
    noise_std: float = 2.0  # grey levels
    drift: float = 0.03  # relative gain drift amplitude
    flicker: float = 0.005  # relative amplitude of the 100 Hz light flicker
    flicker_hz: float = 100.0
    jitter: float = 0.003  # relative frame-to-frame gain jitter (std)
    psf_sigma_px: float = 0.7  # lens + pixel integration blur (Gaussian σ, px)
    vignetting: float = 0.25  # relative brightness lost at the image corners
    highlight_sigma_px: float = 30.0  # size of each light's specular highlight (Gaussian σ, px)
    highlight_offset: float = 0.3  # the lights' highlights sit at u = c ± this × width, v = c
    shake_px_per_mps: float = 3.0  # shake streak std per exposure (px) per m/s of wheel speed
    shake_lever_m: float = 0.3  # mecanum wheel speed = |v| + this × |ω| (m/s)

    @property
    def centre(self) -> float:
        """Pixel coordinate of the optical axis along u and v."""
        return (self.size - 1) / 2.0

    def meta(self) -> dict[str, Any]:
        """Calibration for :attr:`Recording.meta` (JSON-serialisable)."""
        return {"camera": asdict(self), "scale_m_per_px": self.scale_m_per_px, "fps": self.fps,
                "image_size": self.size}

    def image_to_map(self, floor: FloorMap, pose: np.ndarray) -> np.ndarray:
        """Affine (2, 3) taking image pixels ``(u, v)`` to floor-map pixels at world ``pose``
        ``[x, y, yaw]`` (m, m, rad); the map's scale must equal the camera's."""
        x, y, yaw = (float(p) for p in pose)
        c, s = np.cos(yaw), np.sin(yaw)
        k = self.scale_m_per_px / floor.scale
        # R(yaw) @ J with J = [[0, -1], [-1, 0]]: image axes -> body axes (a reflection, because
        # the camera looks down), then body -> world.
        a = k * np.array([[s, -c], [-c, -s]])
        centre = np.full(2, self.centre)
        t = (np.array([x, y]) - np.asarray(floor.origin)) / floor.scale - a @ centre
        return np.hstack([a, t[:, None]])

    def render(
        self,
        floor: FloorMap,
        t: np.ndarray,
        pose: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """Frames (F, size, size) uint8 at times ``t`` (F,) s for world poses ``pose`` (F, 3)."""
        t = np.asarray(t, dtype=float)
        pose = np.asarray(pose, dtype=float)
        n = len(t)
        size = self.size
        out = np.empty((n, size, size), np.uint8)
        if n == 0:
            return out
        gain = self._gain(t, rng)
        pad = 32
        bank = rng.standard_normal((_NOISE_BANK, size + pad, size + pad), dtype=np.float32)
        offsets = rng.integers(0, pad + 1, size=(n, 2))
        img = _through_optics(floor, self.psf_sigma_px)
        illum, spec = self._lighting(floor.gloss)
        # The mean of n sub-frames times the illumination, cached per n.
        shade: dict[int, np.ndarray] = {}
        dsize = (size, size)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        border = cv2.BORDER_REFLECT_101
        prev_pose = np.vstack([pose[:1], pose[:-1]])
        prev_t = np.concatenate([t[:1] - 1.0 / self.fps, t[:-1]])
        # Half the image diagonal in px: how far a rotation moves the corners per radian.
        half_diag = np.sqrt(2.0) * self.centre
        # Fractions of the way from the previous frame's pose at which each sub-frame is taken.
        frac_sub = 1.0 - self.exposure_s / (t - prev_t)
        step_m = np.hypot(*(pose[:, :2] - prev_pose[:, :2]).T)  # per frame
        step_rad = np.abs(pose[:, 2] - prev_pose[:, 2])
        moved = (step_m / self.scale_m_per_px + step_rad * half_diag) * (self.exposure_s * self.fps)
        # Camera shake (mecanum rollers): a random streak per exposure, centred on the pose so
        # that it blurs without displacing, with a length that grows with the wheel speed.
        wheel = (step_m + self.shake_lever_m * step_rad) / np.maximum(t - prev_t, 1e-9)
        streak = np.zeros((n, 2))
        if self.shake_px_per_mps > 0:  # no draw without shake: older recordings stay the same
            streak = (self.shake_px_per_mps * wheel)[:, None] * rng.standard_normal((n, 2))
        streak_len = np.hypot(*streak.T)
        acc = np.empty(dsize, np.float32)
        for k in range(n):
            if max(moved[k], streak_len[k]) < 0.1 or self.blur_subframes <= 1:
                alphas = np.array([1.0 - 0.5 * (1.0 - frac_sub[k])])
            else:
                # enough sub-frames that neighbours are at most ~1 px apart
                subs = max(self.blur_subframes, min(8, int(np.ceil(streak_len[k])) + 1))
                alphas = np.linspace(frac_sub[k], 1.0, subs)
            offsets_px = (np.linspace(-0.5, 0.5, len(alphas)) if len(alphas) > 1
                          else np.zeros(1))[:, None] * streak[k]
            acc.fill(0.0)
            for a, off in zip(alphas, offsets_px, strict=True):
                p = prev_pose[k] + a * (pose[k] - prev_pose[k])
                m = self.image_to_map(floor, p)  # a fresh array
                # an image-plane shift of ``off`` px: map pixel of image (u, v) - off
                m[:, 2] -= m[:, :2] @ off
                acc += cv2.warpAffine(img, m, dsize, flags=flags, borderMode=border)
            if len(alphas) not in shade:
                shade[len(alphas)] = illum / len(alphas)
            cv2.multiply(acc, shade[len(alphas)], dst=acc)
            if spec is not None:
                cv2.add(acc, spec, dst=acc)
            r, c = offsets[k]
            noise = bank[k % _NOISE_BANK, r : r + size, c : c + size]
            cv2.addWeighted(acc, gain[k], noise, self.noise_std, 0.0, dst=out[k], dtype=cv2.CV_8U)
        return out

    def _lighting(self, gloss: float) -> tuple[np.ndarray, np.ndarray | None]:
        """Image-fixed illumination (size, size) float32 (relative) and the specular highlights
        (grey levels, None on a matte floor)."""
        u = np.arange(self.size, dtype=np.float32) - np.float32(self.centre)
        r2 = u[None, :] ** 2 + u[:, None] ** 2
        illum = 1.0 - self.vignetting * r2 / (2.0 * self.centre**2)
        if gloss <= 0:
            return illum.astype(np.float32), None
        du = self.highlight_offset * self.size
        two_s2 = 2.0 * self.highlight_sigma_px**2
        spec = sum(np.exp(-((u[None, :] - side * du) ** 2 + u[:, None] ** 2) / two_s2)
                   for side in (-1.0, 1.0))
        return illum.astype(np.float32), (gloss * spec).astype(np.float32)

    def _gain(self, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Relative brightness (F,) of each frame: drift + exposure-averaged flicker + jitter."""
        periods = rng.uniform(1.5, 4.0, 2)
        phases = rng.uniform(0.0, 2.0 * np.pi, 3)
        drift = 0.5 * self.drift * (
            np.sin(2 * np.pi * t / periods[0] + phases[0])
            + np.sin(2 * np.pi * t / periods[1] + phases[1])
        )
        w = 2.0 * np.pi * self.flicker_hz
        # Mean of cos(w t + φ) over the exposure [t - e, t].
        half = 0.5 * w * self.exposure_s
        flick = self.flicker * np.cos(w * (t - 0.5 * self.exposure_s) + phases[2])
        flick *= np.sinc(half / np.pi)
        jitter = self.jitter * rng.standard_normal(len(t))
        return 1.0 + drift + flick + jitter


def _through_optics(floor: FloorMap, sigma_px: float) -> np.ndarray:
    """The floor map blurred by the camera's point-spread function (cached for the contexts'
    shared maps)."""
    if sigma_px <= 0:
        return floor.image
    if floor.context in CONTEXTS and floor is floor_map(floor.context):
        return _blurred_context(floor.context, float(sigma_px))
    return cv2.GaussianBlur(floor.image, (0, 0), sigma_px)


@functools.lru_cache(maxsize=2 * len(CONTEXTS))
def _blurred_context(context: str, sigma_px: float) -> np.ndarray:
    img = cv2.GaussianBlur(floor_map(context).image, (0, 0), sigma_px)
    img.setflags(write=False)
    return img
