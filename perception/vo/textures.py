"""Floor textures for the simulated downward camera: the paper's ``carpet`` and ``concrete``.

A :class:`FloorMap` is a float32 grey image (rows, cols) in [0, 255] covering a rectangle of the
floor at :data:`MAP_SCALE_M_PER_PX` (the camera's scale, so rendering samples it at ~1:1). Map
pixel ``(col, row)`` is the world point ``(x, y) = origin + scale * (col, row)``.

Textures mix real photographs shipped offline with scikit-image (``skimage.data.gravel()``,
``brick()``, 512×512 uint8) with seeded procedural noise, so the map never repeats exactly over
the run yet keeps a photograph's natural statistics:

* ``carpet`` — low-pile speckled carpet: strong fine speckle (1-3 px grains, ~0.5-1.5 mm) over
  half-scale mirrored gravel. High contrast everywhere and matte (``gloss`` 0).
* ``concrete`` — medium-gloss painted concrete: faint grain at about the camera noise level,
  broad low-frequency mottling (uneven paint), and a low-contrast but *periodic* structure (a
  mirrored brick photograph and trowel ripples). Small LK windows see mostly noise and the
  periodic pattern lets wide searches lock onto the wrong period. Its ``gloss`` makes the
  robot's lights show as specular highlights that stay put in the image while the floor moves
  (rendered by :mod:`perception.vo.camera`).

The map spans world x ∈ [-0.35, 1.55] m, y ∈ [-0.40, 0.40] m (3800 × 1600 px, 24 MB), enough for
the paper's profile (1 m forward, then a turn in place with a 0.14 m field-of-view radius) plus
drift. Outside it the renderer mirrors the map, so longer runs still render.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

CONTEXTS: tuple[str, ...] = ("carpet", "concrete")
#: Map resolution in metres per pixel; equal to the camera's default scale.
MAP_SCALE_M_PER_PX = 5e-4
#: World rectangle covered by the map: (x_min, x_max, y_min, y_max) in metres.
MAP_EXTENT_M: tuple[float, float, float, float] = (-0.35, 1.55, -0.40, 0.40)
#: Peak grey level of the lights' specular highlights on medium-gloss paint.
GLOSS_CONCRETE = 15.0


@dataclass(frozen=True)
class FloorMap:
    """A floor texture: ``image`` (rows, cols) float32 in [0, 255], read-only; ``origin`` the
    world ``(x, y)`` in m of pixel (0, 0); ``scale`` in m/px; ``gloss`` the peak brightness (grey
    levels) of the on-board lights' specular reflection, 0 for a matte floor."""

    context: str
    image: np.ndarray
    origin: tuple[float, float]
    scale: float
    gloss: float = 0.0


def check_context(context: str) -> str:
    """Return ``context`` if it is a known VO context, else raise ValueError."""
    if context not in CONTEXTS:
        raise ValueError(f"unknown VO context '{context}'; choose carpet or concrete")
    return context


def floor_map(context: str) -> FloorMap:
    """The (cached, shared, read-only) floor map of ``context``."""
    return _build(check_context(context))


@functools.lru_cache(maxsize=len(CONTEXTS))
def _build(context: str) -> FloorMap:
    x0, x1, y0, y1 = MAP_EXTENT_M
    s = MAP_SCALE_M_PER_PX
    shape = (int(round((y1 - y0) / s)), int(round((x1 - x0) / s)))
    # Fixed seeds: a context is one physical floor, identical in every recording.
    rng = np.random.default_rng({"carpet": 11, "concrete": 23}[context])
    img = _carpet(shape, rng) if context == "carpet" else _concrete(shape, rng)
    img = np.clip(img, 0.0, 255.0).astype(np.float32)
    img.setflags(write=False)
    gloss = {"carpet": 0.0, "concrete": GLOSS_CONCRETE}[context]
    return FloorMap(context=context, image=img, origin=(x0, y0), scale=s, gloss=gloss)


def _carpet(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    from skimage import data

    gravel = cv2.resize(data.gravel().astype(np.float32), (256, 256), interpolation=cv2.INTER_AREA)
    fine = _noise(shape, 0.8, rng)
    tufts = _noise(shape, 2.0, rng)
    # Sparse bright and dark fibres: the "speckle" of a multi-coloured low-pile carpet.
    specks = np.zeros(shape, np.float32)
    n = shape[0] * shape[1] // 60
    r, c = rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)
    specks[r, c] = rng.choice(np.array([-1.0, 1.0], np.float32), n)
    specks = cv2.GaussianBlur(specks, (0, 0), 0.9) * 9.0
    photo = _unit(_mirror_tile(gravel, shape))
    return 125.0 + 26.0 * fine + 12.0 * tufts + 14.0 * photo + 60.0 * specks


def _concrete(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    from skimage import data

    brick = data.brick().astype(np.float32)
    # High-pass the brick photo: keep its periodic courses, drop its uneven lighting.
    brick = brick - cv2.GaussianBlur(brick, (0, 0), 12.0)
    periodic = _unit(_mirror_tile(brick, shape))
    cols = np.arange(shape[1], dtype=np.float32)
    ripples = np.sin(2.0 * np.pi * cols / 28.0)[None, :]
    grain = _noise(shape, 1.2, rng)
    mottle = _smooth_noise(shape, 30.0, rng)
    return 150.0 + 3.0 * grain + 4.0 * periodic + 1.5 * ripples + 10.0 * mottle


def _noise(shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian white noise blurred with ``sigma`` px, rescaled to unit standard deviation."""
    white = rng.standard_normal(shape, dtype=np.float32)
    return _unit(cv2.GaussianBlur(white, (0, 0), sigma))


def _smooth_noise(shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """As :func:`_noise` for a large ``sigma``, drawn at 1/8 resolution and upsampled (fast)."""
    small = _noise((shape[0] // 8 + 2, shape[1] // 8 + 2), sigma / 8.0, rng)
    big = cv2.resize(small, (8 * small.shape[1], 8 * small.shape[0]), interpolation=cv2.INTER_CUBIC)
    return _unit(big[: shape[0], : shape[1]])


def _unit(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float32) - float(a.mean())
    return a / max(float(a.std()), 1e-6)


def _mirror_tile(tile: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Tile ``tile`` over ``shape`` with alternate copies mirrored, so there are no seams."""
    block = np.block([[tile, tile[:, ::-1]], [tile[::-1, :], tile[::-1, ::-1]]])
    reps = (-(-shape[0] // block.shape[0]), -(-shape[1] // block.shape[1]))
    return np.tile(block, reps)[: shape[0], : shape[1]]
