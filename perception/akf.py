"""Adaptive Kalman filter by covariance matching (paper Sec. III-C, Eqs. 11-12).

The filter tracks a state ``x`` (n,) — here the body velocity ``[vx, vy, omega]`` — with a linear
transition ``F`` (n, n) and observation ``H`` (m, n). It runs on a fixed clock of ``dt`` seconds:
every step predicts, and a step updates only when an observation arrives. Between observations
(a slow sensor, or a sensor that has cut out) the covariance therefore grows by ``Q`` per step,
which is what lets APE see cut-out (Sec. V-A).

Every array carries a leading batch axis B, so one object filters B independent executions at
once (a study, vectorised) or one live stream (B = 1).

Choices the paper leaves open, and why (also in docs/METHOD.md):

* **Transition model.** Constant velocity, ``F = I``: the AKF has no knowledge of the commanded
  motion, as on the robot, and all accelerations are process noise.
* **Q per filter step.** Eq. 11 averages state corrections ``Δx = x⁺ - x⁻``. A correction made
  after ``k`` silent steps accounts for ``k`` steps of process noise, so each outer product is
  divided by ``k`` before it enters the window. Otherwise a 20 Hz sensor would inflate Q tenfold
  against a 200 Hz one and APE would punish slow sensors twice.
* **Q floor, cap and gaps.** Covariance matching is self-consistent at *any* gain: if Q
  shrinks, corrections shrink and Q shrinks further. With a near-perfect sensor (R0 = 1e-6 at
  θ = 0) Q collapses, the gain collapses, and the filter lags every change of speed: SSE would
  be worst where APE is best, and a tuner would walk straight there. So Q (Eq. 11) adapts
  per axis only between a floor ``(q_floor_scale * max_accel * dt)²`` and a cap
  ``(q_ceiling_scale * max_accel * dt)²``, the velocity change of the robot's largest
  acceleration over one step. Defaults: cap at the full bound (with Q free above it,
  innovation matching traded Q against R and ran away, ``benchmarks/bench_akf_choices.py``),
  floor at 0.3 of it (Q down to 9 % of the bound): low enough that the filter trusts a
  precise sensor while the robot is calm — standing still, cruising — high enough that the
  gain never collapses (on the simulator SSE at θ = 0 is 2.7e-6 and falls with r at every
  radius, lower than with Q held at the bound, 7.8e-5 against 1.6e-4 at r = 0.05). Through a
  gap (``gap_steps`` = 1: from the second filter step without an observation on) the
  prediction uses the cap instead of the adapted Q: a Q learnt while the sensor watched a calm
  robot says nothing about what the robot does unseen, and APE's view of cut-out (Sec. V-A)
  depends on the covariance growing at the physical rate. Holding Q at the bound
  (``q_floor_scale = 1``, the default until 2026-12-14) also caps every observation's
  likelihood at what the bound allows, so a VO that only reports while standing could not
  score better than one that reports throughout; the paper's account of AOL on the robot
  (Sec. V-B) needs Q to fall while the robot stands.
* **R from consecutive innovations** (``r_method="lag"``, default). With Q at the acceleration
  bound and a good sensor, R is far below ``H P⁻ Hᵀ``; innovation matching (``R = mean(e eᵀ -
  H P⁻ Hᵀ)``, ``"innovation"``) then sits at its floor and Eq. 12 as printed (``"residual"``)
  has a neutral fixed point, so the filter claims to be better than it is exactly where the
  good parameters are. With ``e_j`` the innovation and ``K_j`` the (diagonal) gain of update j,
  ``E[(1 - K_j) e_j² - e_{j+1} e_j] = R - E[Δv_j ε_j]`` whatever Q is (Mehra 1970): the error
  carried into update j+1 is ``(1 - K_j) ε_j - K_j n_j + Δv_j``. The bias term vanishes for a
  random-walk truth. Needs ``H = I`` and diagonal estimates.
* **R floor.** ``r_floor`` (default 1e-10 per axis) keeps R positive definite when residuals
  vanish; it is far below any sensor's noise.
* **Diagonal or full.** By default only the diagonals of the window estimates are used: the
  axes' noises are independent in the models here, and a full 3x3 estimate from 20 samples is
  noisy and can lose definiteness. ``diagonal=False`` uses the full symmetric estimate with
  eigenvalues floored.
* **Windows.** ``W_Q = W_R = 20`` updates (0.1 s at 200 Hz): long enough to average noise, short
  enough to follow the speed-dependent R across the profile's 1-3 s segments. Until a window
  is full its estimate is the mean of the samples it has, so the initial R is forgotten after
  the first update.
* **Initial values.** ``x0 = 0`` (the robot starts at rest, Sec. IV-D), ``P0 = 1e-4 I``
  (0.01 m/s), ``Q = floor``, ``R = 1e-2 I``: a pessimistic R that the first second of standing
  still replaces by what the sensor really delivers.

With ``adapt=False`` this is a plain Kalman filter, identical to filterpy's ``KalmanFilter``
(Joseph-form update) — the test oracle.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.trajectory import DEFAULT_DT

_LOG_2PI = float(np.log(2.0 * np.pi))
#: The ways to estimate R (see :class:`AKFConfig`).
R_METHODS: tuple[str, ...] = ("innovation", "residual", "lag")


@dataclass(frozen=True)
class AKFConfig:
    """Settings of the adaptive filter; units are those of the state (m/s, rad/s here)."""

    dt: float = DEFAULT_DT
    window_q: int = 20
    window_r: int = 20
    #: per-axis largest acceleration (state units / s²), sets the Q floor
    max_accel: tuple[float, ...] = (2.0, 2.0, 4.0)
    q_floor_scale: float = 0.3
    #: Q is also capped at ``(q_ceiling_scale * max_accel * dt)²`` (None: no cap)
    q_ceiling_scale: float | None = 1.0
    r_floor: float = 1e-10
    p0: float = 1e-4
    r_init: float = 1e-2
    adapt: bool = True
    diagonal: bool = True
    #: "innovation": R = mean(e eᵀ - H P⁻ Hᵀ) over the window; "residual": Eq. 12 as printed;
    #: "lag": R = mean((1 - K) e_j² - e_{j+1} e_j) per axis, from consecutive innovations
    r_method: str = "lag"
    #: after this many filter steps without an observation, predict with the Q cap (the
    #: acceleration bound) instead of the adapted Q; None: always the adapted Q
    gap_steps: int | None = 1

    def __post_init__(self) -> None:
        if self.window_q < 1 or self.window_r < 1:
            raise ValueError("AKF windows must be at least 1")
        if self.r_method not in R_METHODS:
            raise ValueError(f"r_method must be one of {', '.join(R_METHODS)}")
        if self.r_method == "lag" and not self.diagonal:
            raise ValueError("r_method='lag' estimates per axis; it needs diagonal=True")
        if not self.dt > 0:
            raise ValueError("AKF dt must be positive")
        if self.gap_steps is not None and self.gap_steps < 1:
            raise ValueError("gap_steps must be at least 1 (or None)")

    @classmethod
    def preset(cls, name: str, **overrides: object) -> AKFConfig:
        """A named filter of :data:`AKF_PRESETS` (``"default"``, ``"paper"``), with overrides."""
        if name not in AKF_PRESETS:
            raise ValueError(f"unknown AKF preset '{name}'; choose one of {', '.join(AKF_PRESETS)}")
        return cls(**{**AKF_PRESETS[name], **overrides})  # type: ignore[arg-type]

    @property
    def q_floor(self) -> np.ndarray:
        """Per-axis process noise floor per step, shape (n,)."""
        return (self.q_floor_scale * np.asarray(self.max_accel, dtype=float) * self.dt) ** 2

    @property
    def q_ceiling(self) -> np.ndarray:
        """Per-axis process noise cap per step, shape (n,); +inf when uncapped."""
        if self.q_ceiling_scale is None:
            return np.full(len(self.max_accel), np.inf)
        return (self.q_ceiling_scale * np.asarray(self.max_accel, dtype=float) * self.dt) ** 2


#: Named filters, in one place. ``default``: this product's filter (the choices above).
#: ``paper``: Sec. III-C as printed: R by Eq. 12 (``residual``), Q by Eq. 11 with no band (no
#: floor, no cap) and the adapted Q through gaps too; windows and initial values as ours, since
#: the paper gives none. It reproduces the paper's failure modes (docs/METHOD.md).
AKF_PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    "paper": {
        "r_method": "residual",
        "q_floor_scale": 0.0,
        "q_ceiling_scale": None,
        "gap_steps": None,
    },
}


@dataclass
class AdaptiveKalmanFilter:
    """A batch of B filters sharing ``F``, ``H`` and configuration.

    State: ``x`` (B, n), ``P`` (B, n, n), ``Q`` (B, n, n), ``R`` (B, m, m).
    """

    config: AKFConfig = field(default_factory=AKFConfig)
    batch: int = 1
    F: np.ndarray | None = None
    H: np.ndarray | None = None
    x0: np.ndarray | None = None
    P0: np.ndarray | None = None
    Q0: np.ndarray | None = None
    R0: np.ndarray | None = None

    def __post_init__(self) -> None:
        c = self.config
        n = len(c.max_accel) if self.F is None else np.asarray(self.F).shape[0]
        self.F = np.eye(n) if self.F is None else np.asarray(self.F, dtype=float)
        self.H = np.eye(n) if self.H is None else np.asarray(self.H, dtype=float)
        m = self.H.shape[0]
        self.n, self.m = n, m
        if self.adapting and len(c.max_accel) != n:
            raise ValueError(f"max_accel has {len(c.max_accel)} axes, the state has {n}")
        b = self.batch
        self.x = _batched(self.x0, (b, n), np.zeros(n))
        self.P = _batched(self.P0, (b, n, n), c.p0 * np.eye(n))
        q_default = np.diag(c.q_floor) if len(c.max_accel) == n else np.eye(n) * 1e-4
        self.Q = _batched(self.Q0, (b, n, n), q_default)
        self.R = _batched(self.R0, (b, m, m), c.r_init * np.eye(m))
        self._q_floor = c.q_floor if len(c.max_accel) == n else np.zeros(n)
        self._q_ceil = c.q_ceiling if len(c.max_accel) == n else np.full(n, np.inf)
        # Q through gaps: the acceleration bound (the cap, or the floor if uncapped)
        bound = c.q_ceiling if c.q_ceiling_scale is not None else c.q_floor
        self._q_gap = np.diag(bound) if len(c.max_accel) == n else np.zeros((n, n))
        # Sliding windows (Eqs. 11-12). Until a window is full its estimate is the mean of the
        # samples it has, so a pessimistic initial R is forgotten after the first update.
        self._q_win = np.zeros((b, c.window_q, n, n))
        self._r_win = np.zeros((b, c.window_r, m, m))
        self._count = np.zeros(b, dtype=int)
        if self.adapting and c.r_method == "lag" and (m != n or not np.allclose(self.H, np.eye(n))):
            raise ValueError("r_method='lag' needs the state observed directly (H = I)")
        # r_method="lag": the previous update's innovation and gain per axis, (B, m) each.
        self._prev_innov = np.zeros((b, m))
        self._prev_gain = np.zeros((b, m))
        self._since_update = np.zeros(b, dtype=int)
        self._rows = np.arange(b)
        self._eye_n = np.eye(n)
        self._eye_m = np.eye(m)
        # Identity F and H (every built-in system) skip their products: x @ I and I @ P @ I are
        # exactly x and P for finite values, so the numbers are bit for bit the same, and a
        # B = 1 run (one execution on an agent) spends its time in numpy's per-call overhead.
        self._f_eye = bool(np.array_equal(self.F, np.eye(n)))
        self._h_eye = bool(m == n and np.array_equal(self.H, np.eye(n)))
        self._capped = bool(np.isfinite(self._q_ceil).any())
        self._r_floor = np.full(m, c.r_floor)
        #: the last update's innovation (B, m) and its covariance S (B, m, m), all rows
        self.last_innovation: np.ndarray | None = None
        self.last_innovation_cov: np.ndarray | None = None

    @property
    def adapting(self) -> bool:
        return self.config.adapt

    def predict(self) -> None:
        """One filter-clock step: ``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q``."""
        F = self.F
        Q = self.Q
        gap = self.config.gap_steps
        if gap is not None and self.adapting:
            silent = self._since_update >= gap
            if silent.any():
                Q = np.where(silent[:, None, None], self._q_gap, Q)
        if self._f_eye:
            self.P = self.P + Q
        else:
            self.x = self.x @ F.T
            self.P = F @ self.P @ F.T + Q
        self._since_update += 1

    def update(self, z: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Fuse observations ``z`` (B, m) where ``mask`` (B,) is True.

        Returns the observation log-likelihood under the predicted innovation covariance
        ``S = H P⁻ Hᵀ + R`` for each row, NaN where no observation was fused.
        """
        z = np.asarray(z, dtype=float).reshape(self.batch, self.m)
        if mask is None:
            every = True
        else:
            mask = np.asarray(mask, dtype=bool)
            if not mask.any():
                return np.full(self.batch, np.nan)
            every = bool(mask.all())
        H, R = self.H, self.R
        x_prior, P_prior = self.x, self.P
        if self._h_eye:
            innov = z - x_prior
            S = P_prior + R
            S_inv = np.linalg.inv(S)
            K = P_prior @ S_inv
            IKH = self._eye_n - K
        else:
            innov = z - x_prior @ H.T
            S = H @ P_prior @ H.T + R
            S_inv = np.linalg.inv(S)
            K = P_prior @ H.T @ S_inv
            IKH = self._eye_n - K @ H
        x_post = x_prior + np.einsum("bij,bj->bi", K, innov)
        Kt = np.swapaxes(K, 1, 2)
        P_post = IKH @ P_prior @ np.swapaxes(IKH, 1, 2) + K @ R @ Kt
        P_post = 0.5 * (P_post + np.swapaxes(P_post, 1, 2))
        _, logdet = np.linalg.slogdet(S)
        maha = np.einsum("bi,bij,bj->b", innov, S_inv, innov)
        loglik = -0.5 * (self.m * _LOG_2PI + logdet + maha)

        # Kept for diagnostics (perception.diagnostics): references only, no extra work.
        self.last_innovation, self.last_innovation_cov = innov, S
        resid = z - x_post if self._h_eye else z - x_post @ H.T
        if every:  # the common case: no masking, no selection (same numbers, less overhead)
            if self.adapting:
                self._adapt(None, x_post - x_prior, innov, resid, P_prior, P_post, K)
            self.x, self.P = x_post, P_post
            self._since_update[:] = 0
            return loglik
        if self.adapting:
            self._adapt(mask, x_post - x_prior, innov, resid, P_prior, P_post, K)
        self.x = np.where(mask[:, None], x_post, x_prior)
        self.P = np.where(mask[:, None, None], P_post, P_prior)
        self._since_update = np.where(mask, 0, self._since_update)
        return np.where(mask, loglik, np.nan)

    def _adapt(
        self,
        mask: np.ndarray | None,
        dx: np.ndarray,
        innov: np.ndarray,
        resid: np.ndarray,
        P_prior: np.ndarray,
        P_post: np.ndarray,
        K: np.ndarray,
    ) -> None:
        """Covariance matching on rows in ``mask`` (None: every row): Eq. 11 for Q (per step),
        R by ``r_method``."""
        c = self.config
        H = self.H
        if mask is None:  # every row: views instead of copies, the same numbers
            rows: np.ndarray | slice = slice(None)
            at = self._rows
            since = self._since_update
        else:
            rows = at = self._rows[mask]
            dx, innov, resid = dx[mask], innov[mask], resid[mask]
            P_prior, P_post, K = P_prior[rows], P_post[rows], K[rows]
            since = self._since_update[mask]
        steps = np.maximum(since, 1)[:, None, None]
        count = self._count[rows]
        self._q_win[at, count % c.window_q] = _outer(dx) / steps
        if c.r_method == "residual":
            self._r_win[at, count % c.window_r] = _outer(resid)
        elif c.r_method == "lag":
            e = innov
            first = count == 0
            e0, k0 = self._prev_innov[rows], self._prev_gain[rows]
            # E[(1 - K_j) e_j² - e_{j+1} e_j] = R whatever Q is (see the module docstring).
            sample = (1.0 - k0) * e0**2 - e * e0
            # The first update has no predecessor: innovation matching once.
            p_diag = np.diagonal(P_prior, axis1=1, axis2=2)
            sample = np.where(first[:, None], e**2 - p_diag, sample)
            self._r_win[at, count % c.window_r] = sample[:, :, None] * self._eye_m
            self._prev_innov[rows] = e
            self._prev_gain[rows] = np.diagonal(K, axis1=1, axis2=2)
        else:
            hph = P_prior if self._h_eye else H @ P_prior @ H.T
            self._r_win[at, count % c.window_r] = _outer(innov) - hph
        count = count + 1
        self._count[rows] = count
        nq = np.minimum(count, c.window_q)[:, None, None]
        nr = np.minimum(count, c.window_r)[:, None, None]
        q_new = self._q_win[rows].sum(axis=1) / nq
        r_new = self._r_win[rows].sum(axis=1) / nr
        if c.r_method == "residual":
            r_new = r_new + (P_post if self._h_eye else H @ P_post @ H.T)
        q_new = _floor_cov(q_new, self._q_floor, c.diagonal, self._eye_n)
        if self._capped:
            q_new = _cap_cov(q_new, self._q_ceil)
        self.Q[rows] = q_new
        self.R[rows] = _floor_cov(r_new, self._r_floor, c.diagonal, self._eye_m)

    def step(self, z: np.ndarray | None) -> float:
        """Live use (B = 1): predict one clock step, fuse ``z`` (m,) if given; returns log-lik."""
        if self.batch != 1:
            raise ValueError("step() is for a single live stream (batch=1); use predict/update")
        self.predict()
        if z is None:
            return float("nan")
        return float(self.update(np.asarray(z, dtype=float)[None, :])[0])


@dataclass(frozen=True)
class FilterTrace:
    """What an AKF run leaves behind, on the filter clock.

    ``x`` (B, T, n) posterior mean after each step; ``p_trace`` (B, T) trace of the posterior
    covariance (the APE integrand, Eq. 10); ``loglik`` (B, T), NaN where no observation.
    With ``run_akf(..., innovations=True)`` also ``innovation`` (B, T, m), the innovation
    ``e = z - H x⁻``, and ``innovation_cov`` (B, T, m, m), its predicted covariance
    ``S = H P⁻ Hᵀ + R`` (both NaN where no observation); None otherwise.
    """

    x: np.ndarray
    p_trace: np.ndarray
    loglik: np.ndarray
    innovation: np.ndarray | None = None
    innovation_cov: np.ndarray | None = None

    def rows(self, index: int | slice) -> FilterTrace:
        """The executions ``index`` of the batch, keeping the batch axis (an int gives B = 1)."""
        sel = slice(index, index + 1) if isinstance(index, int) else index
        e, S = self.innovation, self.innovation_cov
        return FilterTrace(
            self.x[sel],
            self.p_trace[sel],
            self.loglik[sel],
            None if e is None else e[sel],
            None if S is None else S[sel],
        )


def run_akf(
    obs: np.ndarray,
    mask: np.ndarray,
    config: AKFConfig | None = None,
    innovations: bool = False,
    **filter_kwargs: np.ndarray,
) -> FilterTrace:
    """Filter B executions of observations on the clock: ``obs`` (B, T, m), ``mask`` (B, T).

    ``innovations=True`` also keeps each update's innovation and its covariance (for the
    consistency diagnostics); the filter's numbers are the same either way.
    """
    obs = np.asarray(obs, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    b, steps, _ = obs.shape
    akf = AdaptiveKalmanFilter(config or AKFConfig(), batch=b, **filter_kwargs)
    xs = np.empty((b, steps, akf.n))
    tr = np.empty((b, steps))
    ll = np.full((b, steps), np.nan)
    e = np.full((b, steps, akf.m), np.nan) if innovations else None
    S = np.full((b, steps, akf.m, akf.m), np.nan) if innovations else None
    fused_any, fused_all = mask.any(axis=0), mask.all(axis=0)
    for k in range(steps):
        akf.predict()
        if fused_any[k]:
            ll[:, k] = akf.update(obs[:, k], None if fused_all[k] else mask[:, k])
            if innovations:
                fused = mask[:, k]
                e[fused, k] = akf.last_innovation[fused]
                S[fused, k] = akf.last_innovation_cov[fused]
        xs[:, k] = akf.x
        tr[:, k] = np.trace(akf.P, axis1=1, axis2=2)
    return FilterTrace(x=xs, p_trace=tr, loglik=ll, innovation=e, innovation_cov=S)


def _batched(value: np.ndarray | None, shape: tuple[int, ...], default: np.ndarray) -> np.ndarray:
    arr = default if value is None else np.asarray(value, dtype=float)
    return np.broadcast_to(arr, shape).copy()


def _outer(v: np.ndarray) -> np.ndarray:
    return v[:, :, None] * v[:, None, :]


def _floor_cov(C: np.ndarray, floor: np.ndarray, diagonal: bool,
               eye: np.ndarray | None = None) -> np.ndarray:
    """Keep covariances (B, k, k) positive definite: per-axis floor, diagonal or full
    (``eye``: the k × k identity, when the caller keeps one)."""
    if diagonal:
        d = np.maximum(np.diagonal(C, axis1=1, axis2=2), floor)
        return d[:, :, None] * (np.eye(C.shape[1]) if eye is None else eye)
    C = 0.5 * (C + np.swapaxes(C, 1, 2))
    w, V = np.linalg.eigh(C)
    w = np.maximum(w, floor.min())
    out = (V * w[:, None, :]) @ np.swapaxes(V, 1, 2)
    # The eigen-floor alone would let a single axis fall below its own floor.
    idx = np.arange(C.shape[1])
    out[:, idx, idx] = np.maximum(out[:, idx, idx], floor)
    return out


def _cap_cov(C: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """Scale rows/columns of covariances (B, k, k) so no variance exceeds ``cap`` (k,)."""
    var = np.diagonal(C, axis1=1, axis2=2)
    scale = np.sqrt(np.minimum(1.0, cap / np.maximum(var, 1e-300)))
    return C * scale[:, :, None] * scale[:, None, :]
