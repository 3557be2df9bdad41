"""``gp-bo``: Bayesian optimisation with a Gaussian process (Matern 5/2 + noise) and EI.

Phases, each a pure function of (seed, options, told pairs, pending points):

1. Initial design: while fewer than ``n_initial_points`` points are told or pending, propose the
   first unused point of a space-filling design generated up front from the seed (Latin
   hypercube optimised for centred discrepancy by default, or scrambled Sobol, or uniform).
2. Fallback: if the design is used up but fewer than ``MIN_TOLD`` points have been told (a big
   first batch), propose uniform draws; a GP cannot be fitted to nothing but pending points.
3. Model, rebuilt for every proposal:

   - Surrogate: skopt's default GP (``cook_estimator("GP")``): Constant * Matern(nu=2.5) with
     one length scale per dimension on [0, 1]^dim, a WhiteKernel noise, ``normalize_y``. It is
     fitted to the told model values after ``y_transform`` (below), a monotone map.
   - Hyperparameters: fitted on the *told* points only, by maximum a posteriori rather than
     maximum likelihood (below), ``random_state`` derived from (seed, number told), cached per
     number told since told history only grows.
   - Proposal model: the same GP with those hyperparameters fixed, conditioned on the told
     points plus every pending point at the constant-liar value ``min(told values)`` (skopt's
     ``cl_min``). The lie pushes the acquisition away from running trials, and keeping the
     lies out of the hyperparameter fit stops them from shrinking the length scales.
     Conditioning with fixed hyperparameters is one Cholesky, so a batch of k points costs one
     hyperparameter fit plus k acquisition optimisations, not k fits.
   - Acquisition (EI by default, skopt's functions) maximised as skopt's ``acq_optimizer``
     "lbfgs" does: 10,000 uniform candidates, then L-BFGS (20 iterations) from the best 5;
     ``random_state`` derived from (seed, number told, number pending). The loop is ours
     rather than a fresh ``skopt.Optimizer`` so that the GP can keep the prior mean below.

   ``ask(n)`` is n successive single asks, each seeing the previous ones as pending, which is
   what ``Optimizer.ask(n_points=n, strategy="cl_min")`` does, minus its per-point refits.
4. Local model, once more than ``local_threshold`` (150) points are told: phase 3 on the
   ``local_size`` (100) told points nearest the incumbent only, searched inside a cube around
   the incumbent (see "Scaling" below). At or below the threshold nothing of phase 3 changes.

Three changes to skopt's defaults, all generic (the same settings for every objective, system
and model; nothing here knows where an optimum is) and all measured (see "Evidence" below):

- **Hyperparameter priors** (``length_scale_prior``, ``noise_prior``). With 10-30 points and 8
  hyperparameters, maximum likelihood is ill-posed: on the simulator it flipped length scales
  between the bounds 0.01 and 100 from one trial to the next (a dimension at 100 is switched
  off, one at 0.1 makes the GP forget everything a step away), and with a prior on the length
  scales alone it fell into the "everything is noise" optimum (noise 1, amplitude 0.01).
  Log-normal priors fix both, as GPyTorch/BoTorch do by default: length scales on the unit
  cube with median 0.5 and log-sd 1 (so 0.07..3.7 within two sd), noise variance (in units
  of the normalised values) with median 0.01 and log-sd 2.3 (one decade per sd); the
  optimiser starts at the medians.
- **Pessimistic prior mean** (``prior_mean="max"``). With ``normalize_y`` the GP reverts to the
  *mean* of the told values away from the data, so in 6-D every unexplored corner looks like
  an average point with full variance and EI keeps paying for exploration there (on the
  simulator it proposed box corners four times in a row after 20 trials). Reverting to the
  *worst* told value instead (De Ath, Fieldsend, Everson, "What do you mean? The role of the
  mean function in Bayesian optimisation", GECCO 2020, who found it best in higher
  dimensions) keeps EI's exploration where the model has reason to hope. The hyperparameters
  are still fitted with the usual mean-centring; only the conditioning uses the worst value.
- **Output power transform** (``y_transform="power"``): the GP is fitted to a Yeo-Johnson
  transform of the standardised values, lambda by maximum likelihood (scikit-learn's
  ``PowerTransformer``), as HEBO does (Cowen-Rivers et al., JAIR 2022). It is strictly
  monotone, so rankings and the optimum are unchanged; it tempers skewed values such as a
  sensor cutting out (a cliff of +0.9 decades of APE). On the standard functions below it is
  neutral (better on Levy, worse on Rosenbrock, equal elsewhere); on the simulator it made
  APE and SSE tuning more reliable on DNRC and AOL tuning slightly worse. It was chosen with
  the simulator in view, which is why the neutral standard-function results are given here.

Optional, off by default: ``y_transform="copula"`` fits the GP to normal quantiles of the
ranks of the told values (Gaussian copula, Salinas et al. 2020). It turns cliffs and plateaus
into smooth slopes, but discards magnitudes: with the old settings it hurt on Hartmann-6
(median best after 60 of 6 seeds -2.75 against -3.31), so it is not the default.

Evidence: best value found, median over seeds ("old" = skopt's defaults as before these
changes, seeds 0-5; "priors+max" without and "new" with the power transform, seeds 0-11):

=============================  ======  ==========  ======  ========
function (6-D)                 budget  old         p.+max  new
=============================  ======  ==========  ======  ========
Hartmann-6 (min -3.32237)      60      -3.306      -3.315  -3.317
Levy                           30      12.7        5.0     4.1
Styblinski-Tang (min -235)     30      -145        -184    -186
log(1 + Rosenbrock)            30      6.07        3.44    3.74
log10 shifted sphere           30      -0.86       -1.61   -1.60
=============================  ======  ==========  ======  ========

On the simulator (benchmarks/bench_tuning.py, 5 seeds, APE, 30 trials) the median ‖θ‖ of the
chosen trial went from 0.76 (old, DNRC) to 0.13-0.18 (new, DN/DNR/DNRC), and to 0.16-0.19 with
the final filter (lag R estimate); the optimum is 0.

Per-point noise (``set_noise``, off unless called): a trial whose value is the mean of a few
noisy executions is told together with the variance of that mean (model units), and the GP
adds it to the diagonal of K(X, X) (scikit-learn's ``alpha`` array) on top of the fitted
WhiteKernel, i.e. a heteroscedastic noise term: a trial of 2 executions pulls the posterior less
than one of 10. The variance is carried through ``y_transform`` by its local slope (delta
method) and into the GP's normalised units. Without ``set_noise`` nothing changes.

The predictive distribution at the last model proposal (``last_prediction``, model units) is
what a campaign's stopping rule reads its expected improvement from.

Differences from a long-lived ``skopt.Optimizer``:

- ``gp_hedge`` cannot accumulate its portfolio gains (they depend on every past model, which a
  rebuild would have to refit), so it picks EI, LCB or PI uniformly at random (derived seed)
  at each step, as a fresh skopt optimizer does.
- ``gp_n_restarts`` defaults to 0 (skopt: 2): the posterior is maximised once, from the prior
  medians. At 100 points each random restart costs ~0.25 s on 2 cores, which alone would
  break the 0.5 s tell+ask budget.

Cost (benchmarks/bench_strategies.py, 2 cores shared with other jobs, median of 5): tell+ask
0.09-0.17 s at 10 trials and 0.20-0.38 s at 100 (budget 0.5 s); ``ask(4)`` at 100 0.66-1.1 s.
Two fixes make that possible: BLAS is limited to one thread inside a proposal, and
``FastStdGPR`` computes the predictive std of the acquisition candidates through a matrix
product instead of skopt's three-operand einsum. The initial design is cached per
(generator, seed, size), since a campaign rebuilds its strategy before every ask.

Scaling (phase 4). The exact model grows with the told points n: the hyperparameter fit
evaluates an O(n^3) likelihood and its O(n^2 dim) gradient about 25 times, and the predictive
std of the 10,000 candidates costs O(10^4 n^2). A proposal took 0.18 s at 50 told points,
0.6 s at 200 (fit 0.22 s, acquisition 0.33 s), 1.7 s at 400 (fit 1.0 s, acquisition 0.6 s),
5.5 s at 800. Above ``LOCAL_THRESHOLD`` told points the proposal uses a local model instead:

- the ``LOCAL_SIZE`` told points nearest (Euclidean on [0, 1]^dim) to the incumbent, the
  lowest told value; ties go to the first in canonical order, so the subset is a function of
  the multiset of told pairs and rebuilds stay exact;
- hyperparameters fitted (MAP, as above) on those points only, and the proposal GP
  conditioned on them plus every pending point (constant liar, as above);
- candidates and L-BFGS confined to a trust region around the incumbent, as in TuRBO
  (Eriksson et al., "Scalable global optimization via local Bayesian optimization", NeurIPS
  2019): by default (``local_region="neighbours"``) the cube centred on the incumbent whose
  half side is its distance to the ``2 · dim``-th nearest told point (0.01 to 0.5 on
  [0, 1]^dim). Without a region the local GP would take explored but discarded regions for
  unexplored ones (it has forgotten them) and send EI there. TuRBO sizes its region from
  counters of successes and failures, which depend on the order of tells; here the size
  comes from the data: the region shrinks as the told points gather around the incumbent.
  The first version (``local_region="bounds"``: the 100 points' bounding box widened by
  ``LOCAL_MARGIN``) spans most of [0, 1]^6 at 270 told points, and its proposals sampled
  7-65x worse than the exact model's. At 300 trials (DN and DNR+C × 3 seeds, common random
  numbers) the cube's proposals sampled 0.12-1.0x the exact model's median SSE, and its best
  trial validated at a median 0.35x (DN) and 1.0x (DNR+C) the exact model's SSE, worse on
  one of the six runs (DNR+C seed 1: 3.3x; the box: 6.2x there) (docs/BENCHMARKS.md,
  "gp-bo at 1,000 trials").

The cost is then that of a 100-point fit whatever n (bounded, plus O(n) bookkeeping).
Rejected: refitting the hyperparameters only every j tells needs "the points told by the
last multiple of j", which the multiset of told pairs does not say (they arrive in canonical,
not tell, order), so it cannot be rebuilt exactly; and conditioning plus the candidates' std
alone stay O(n^2) per proposal. Fewer candidates or a cheaper std leave the O(n^3) fit.
The threshold sits where the exact model costs about 0.35 s. Cost (benchmarks/
bench_gp_scaling.py, rebuild + ask, CPU seconds, median of 3): 0.23 s at 300 and 1,000 told
points, against 1.1 s and 15.2 s exact; ask() alone at load 1 took 0.12 s at 1,000 with 100
local points and 0.22 s with 150. Below the threshold the code is unchanged: bench_tuning
(--quick) gave identical histories, choices and validation SSE for all 36 campaigns.
Quality above the threshold is measured by the same benchmark (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import fmin_l_bfgs_b
from scipy.stats import norm, qmc, rankdata
from sklearn.preprocessing import PowerTransformer
from skopt.acquisition import _gaussian_acquisition, gaussian_acquisition_1D
from skopt.learning import GaussianProcessRegressor
from skopt.learning.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel
from threadpoolctl import threadpool_limits

from tuner.strategies.base import (
    DEFAULT_DIM,
    LOWER,
    UPPER,
    Strategy,
    child_seed,
    first_unused_draw,
    stream_draws,
    used_mask,
)

ACQ_FUNCS: tuple[str, ...] = ("EI", "gp_hedge", "LCB", "PI")
ACQ_OPTIMIZERS: tuple[str, ...] = ("lbfgs", "sampling")
INITIAL_DESIGNS: tuple[str, ...] = ("lhs", "sobol", "random")
PRIOR_MEANS: tuple[str, ...] = ("max", "mean")
Y_TRANSFORMS: tuple[str, ...] = ("none", "copula", "power")
MIN_TOLD: int = 2
"""Told points needed before the GP is used (fewer: uniform fallback draws)."""

LOCAL_THRESHOLD: int = 150
"""Told points above which the proposal uses the local model (module docstring, "Scaling")."""

LOCAL_SIZE: int = 100
"""Told points nearest the incumbent that the local model is fitted to."""

LOCAL_MARGIN: float = 0.1
"""``local_region="bounds"``: the trust region is the local points' bounding box widened by
this fraction of its width."""

LOCAL_REGIONS: tuple[str, ...] = ("bounds", "neighbours")
"""How the local model's trust region is drawn: ``bounds``, the local points' bounding box
(widened by ``LOCAL_MARGIN``); ``neighbours``, a cube centred on the incumbent whose half side
is its distance to the ``2 · dim``-th nearest told point (within ``LOCAL_HALF_WIDTH``)."""

LOCAL_HALF_WIDTH: tuple[float, float] = (0.01, 0.5)
"""``local_region="neighbours"``: smallest and largest half side of the cube, on [0, 1]^dim."""

LENGTH_SCALE_PRIOR: tuple[float, float] = (0.5, 1.0)
"""Log-normal prior of each length scale on [0, 1]^dim: (median, sd of the natural log)."""

NOISE_PRIOR: tuple[float, float] = (0.01, 2.3)
"""Log-normal prior of the noise variance, in units of the normalised values: (median, sd)."""

LENGTH_SCALE_BOUNDS: tuple[float, float] = (0.01, 100.0)
AMPLITUDE_BOUNDS: tuple[float, float] = (0.01, 1000.0)
NOISE_BOUNDS: tuple[float, float] = (1e-5, 1e5)
"""Hyperparameter bounds, as in skopt's ``cook_estimator("GP")``."""

# Stream / key ids for derived seeds; fixed so that stored sessions stay reproducible.
_KEY_DESIGN = 10
_KEY_FALLBACK = 11
_KEY_HYPER = 12
_KEY_ACQ = 13


class GPBOStrategy(Strategy):
    """GP-based Bayesian optimisation (Matern 5/2 + noise, EI) on [-1, 1]^dim.

    Priors are ``(median, sd of log)`` pairs, or None for plain maximum likelihood (then the
    optimiser starts at 1, as skopt's does). ``xi`` / ``kappa`` are EI/PI's and LCB's
    exploration parameters (skopt's defaults), in units of the (normalised) model values.
    Above ``local_threshold`` told points (None: never) the proposal fits and searches a local
    model of the ``local_size`` told points nearest the incumbent, inside the trust region
    ``local_region`` (``LOCAL_REGIONS``; module docstring, phase 4 and "Scaling").
    """

    name = "gp-bo"

    def __init__(
        self,
        seed: int,
        dim: int = DEFAULT_DIM,
        *,
        n_initial_points: int = 10,
        initial_point_generator: str = "lhs",
        acq_func: str = "EI",
        acq_optimizer: str = "lbfgs",
        acq_n_points: int = 10_000,
        acq_n_restarts: int = 5,
        gp_n_restarts: int = 0,
        length_scale_prior: Sequence[float] | None = LENGTH_SCALE_PRIOR,
        noise_prior: Sequence[float] | None = NOISE_PRIOR,
        prior_mean: str = "max",
        y_transform: str = "power",
        xi: float = 0.01,
        kappa: float = 1.96,
        local_threshold: int | None = LOCAL_THRESHOLD,
        local_size: int = LOCAL_SIZE,
        local_region: str = "neighbours",
    ) -> None:
        super().__init__(seed=seed, dim=dim)
        _check_int("n_initial_points", n_initial_points, 0)
        _check_int("acq_n_points", acq_n_points, 1)
        _check_int("acq_n_restarts", acq_n_restarts, 1)
        _check_int("gp_n_restarts", gp_n_restarts, 0)
        if local_threshold is not None:
            _check_int("local_threshold", local_threshold, MIN_TOLD)
        _check_int("local_size", local_size, MIN_TOLD)
        _check_choice("initial_point_generator", initial_point_generator, INITIAL_DESIGNS)
        _check_choice("acq_func", acq_func, ACQ_FUNCS)
        _check_choice("acq_optimizer", acq_optimizer, ACQ_OPTIMIZERS)
        _check_choice("prior_mean", prior_mean, PRIOR_MEANS)
        _check_choice("y_transform", y_transform, Y_TRANSFORMS)
        _check_choice("local_region", local_region, LOCAL_REGIONS)
        self.n_initial_points = n_initial_points
        self.initial_point_generator = initial_point_generator
        self.acq_func = acq_func
        self.acq_optimizer = acq_optimizer
        self.acq_n_points = acq_n_points
        self.acq_n_restarts = acq_n_restarts
        self.gp_n_restarts = gp_n_restarts
        self.length_scale_prior = _check_prior("length_scale_prior", length_scale_prior)
        self.noise_prior = _check_prior("noise_prior", noise_prior)
        self.prior_mean = prior_mean
        self.y_transform = y_transform
        self.xi = _check_nonneg("xi", xi)
        self.kappa = _check_nonneg("kappa", kappa)
        self.local_threshold = local_threshold
        self.local_size = local_size
        self.local_region = local_region
        self._design = self._make_design()
        self._kernel_cache: tuple[int, Any] | None = None
        self._noise_x = np.zeros((0, dim))
        self._noise_var = np.zeros(0)
        self._last: tuple[Any, np.ndarray, np.ndarray, float, float] | None = None

    def set_noise(self, thetas: Sequence[Sequence[float]] | np.ndarray,
                  variances: Sequence[float] | np.ndarray) -> None:
        """Variance (model units, >= 0) of the told value at each θ (m, dim); a told point
        not listed here has none beyond the GP's WhiteKernel."""
        x = np.asarray(thetas, dtype=np.float64).reshape(-1, self.dim)
        v = np.asarray(variances, dtype=np.float64).reshape(-1)
        if v.shape[0] != x.shape[0] or not np.all(np.isfinite(v)) or np.any(v < 0):
            raise ValueError("set_noise needs one finite variance >= 0 per θ")
        self._noise_x, self._noise_var = x, v
        self._kernel_cache = None

    def _told_noise(self, told_x: np.ndarray) -> np.ndarray | None:
        """Model-space variance of each told value (n,), or None when none was set."""
        if self._noise_var.size == 0:
            return None
        out = np.zeros(told_x.shape[0])
        for i, x in enumerate(told_x):
            hit = np.flatnonzero(np.abs(self._noise_x - x).max(axis=1) <= 1e-9)
            if hit.size:
                out[i] = self._noise_var[hit[0]]
        return out

    @property
    def last_prediction(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Predictive distribution of the model value at the last model-based proposal, as
        Gauss-Hermite nodes and weights ((q,), (q,), weights sum to 1); None if the last
        proposal came from the initial design or a fallback draw."""
        if self._last is None:
            return None
        gp, x_unit, told_y, shift, scale = self._last
        mu, sd = gp.predict(x_unit[None, :], return_std=True)
        nodes, weights = np.polynomial.hermite_e.hermegauss(21)
        y_gp = (float(mu[0]) + float(sd[0]) * nodes) * scale + shift
        return self._untransform(told_y, y_gp), weights / weights.sum()

    def _untransform(self, told_y: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Inverse of ``_transform`` (fitted to ``told_y``) at GP-space ``values``."""
        if self.y_transform == "none" or told_y.shape[0] < 2 or (
                self.y_transform == "power" and np.ptp(told_y) == 0):
            return values
        if self.y_transform == "power":
            # Yeo-Johnson's closed-form inverse is undefined beyond a bound for some lambda;
            # interpolating the (finite, increasing) forward map on a wide grid is not.
            mean, std = told_y.mean(), told_y.std()
            z = (told_y - mean) / std
            grid = np.linspace(z.min() - 3 * np.ptp(z), z.max() + 3 * np.ptp(z), 2001)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pt = PowerTransformer(method="yeo-johnson").fit(z[:, None])
                forward = pt.transform(grid[:, None])[:, 0]
            return np.interp(values, forward, grid) * std + mean
        # Copula: interpolate the empirical quantiles (ranks -> normal scores -> values).
        order = np.sort(told_y)
        scores = norm.ppf((np.arange(1, order.size + 1) - 0.5) / order.size)
        return np.interp(values, scores, order)

    def _transform_slope(self, told_y: np.ndarray, y: np.ndarray) -> np.ndarray:
        """d(_transform)/dy at the told values (n,), for carrying their noise into GP space."""
        if self.y_transform == "none" or told_y.shape[0] < 2 or np.ptp(told_y) == 0:
            return np.ones_like(told_y)
        if self.y_transform == "copula":  # ranks have no slope: use the global one
            return np.full_like(told_y, float(np.std(y)) / float(np.std(told_y)))
        z = (told_y - told_y.mean()) / told_y.std()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pt = PowerTransformer(method="yeo-johnson").fit(z[:, None])
            h = 1e-4
            up = pt.transform((z + h)[:, None])[:, 0]
            down = pt.transform((z - h)[:, None])[:, 0]
        return (up - down) / (2 * h) / told_y.std()

    @property
    def initial_design(self) -> np.ndarray:
        """The space-filling initial design, shape (n_initial_points, dim)."""
        return self._design.copy()

    def _make_design(self) -> np.ndarray:
        return _initial_design(self.initial_point_generator, self.seed, self.n_initial_points,
                               self.dim)

    def _propose(self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray) -> np.ndarray:
        self._last = None
        used = np.concatenate([told_x, pending])
        if used.shape[0] < self.n_initial_points:
            free = np.flatnonzero(~used_mask(self._design, used))
            if free.size:
                return self._design[free[0]]
        if told_x.shape[0] < MIN_TOLD:
            return first_unused_draw(self.seed, _KEY_FALLBACK, self.dim, used)
        # The GP works on ~100x100 matrices and L-BFGS on 6-vectors: multi-threaded OpenBLAS
        # only adds wake-up latency there, and on 2 cores it made one ask 3-4x slower (cho_solve
        # 7 ms instead of 0.1 ms). scikit-learn depends on threadpoolctl, so it is available.
        with threadpool_limits(limits=1, user_api="blas"):
            return self._model_proposal(told_x, told_y, pending)

    def _transform(self, told_y: np.ndarray) -> np.ndarray:
        """Model values (n,) -> the values the GP is fitted to (n,), strictly monotone."""
        if self.y_transform == "none" or told_y.shape[0] < 2:
            return told_y
        if self.y_transform == "power":
            if np.ptp(told_y) == 0:
                return told_y
            # Standardised first, as HEBO does, so that lambda does not depend on the units.
            z = (told_y - told_y.mean()) / told_y.std()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # lambda search overflow on extreme data
                return PowerTransformer(method="yeo-johnson").fit_transform(z[:, None])[:, 0]
        ranks = rankdata(told_y)  # ties (e.g. penalised trials) share their mean rank
        return norm.ppf((ranks - 0.5) / told_y.shape[0])

    def _fixed_kernel(self, told_x: np.ndarray, told_y: np.ndarray, n: int,
                      alpha: np.ndarray | None = None) -> Any:
        """Kernel with hyperparameters fitted (MAP) on these points, for ``n`` told in all;
        ``alpha``: per-point noise variance in GP units (``set_noise``).

        Cached per ``n``: the points are a function of the told history, which only grows.
        """
        if self._kernel_cache is not None and self._kernel_cache[0] == n:
            return self._kernel_cache[1]
        ls0 = 1.0 if self.length_scale_prior is None else self.length_scale_prior[0]
        noise0 = 1.0 if self.noise_prior is None else self.noise_prior[0]
        # cook_estimator("GP")'s kernel, started at the prior medians.
        kernel = ConstantKernel(1.0, AMPLITUDE_BOUNDS) * Matern(
            length_scale=np.full(self.dim, ls0),
            length_scale_bounds=[LENGTH_SCALE_BOUNDS] * self.dim,
            nu=2.5,
        ) + WhiteKernel(noise_level=noise0, noise_level_bounds=NOISE_BOUNDS)
        est = GaussianProcessRegressor(
            kernel=kernel,
            normalize_y=True,
            noise="gaussian",
            n_restarts_optimizer=self.gp_n_restarts,
            random_state=child_seed(self.seed, _KEY_HYPER, n),
        )
        if alpha is not None:  # per-point noise, in the units normalize_y gives the values
            est.alpha = alpha / (float(np.var(told_y)) or 1.0) + 1e-10
        if self.length_scale_prior is not None or self.noise_prior is not None:
            est.optimizer = _map_optimizer(self.length_scale_prior, self.noise_prior)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ConvergenceWarning at hyperparameter bounds
            est.fit(_to_unit(told_x), told_y)
        # skopt zeroes the fitted noise inside kernel_ (for noise-free predictions) and keeps
        # it in noise_; put it back so the conditioned GP uses the same noise for K(X, X).
        kernel = est.kernel_.k1 + WhiteKernel(noise_level=float(est.noise_))
        self._kernel_cache = (n, kernel)
        return kernel

    def _model_proposal(
        self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray
    ) -> np.ndarray:
        n_told, n_pend = told_x.shape[0], pending.shape[0]
        y = self._transform(told_y)
        noise = self._told_noise(told_x)
        var_gp = None if noise is None else noise * self._transform_slope(told_y, y) ** 2
        region = None
        if self.local_threshold is not None and n_told > self.local_threshold:
            unit = _to_unit(told_x)
            keep, region = _local_subset(unit, y, self.local_size)
            if self.local_region == "neighbours":
                region = _neighbour_region(unit, y, 2 * self.dim)
            told_x, y = told_x[keep], y[keep]
            var_gp = None if var_gp is None else var_gp[keep]
        kernel = self._fixed_kernel(told_x, y, n_told, var_gp)
        xs = _to_unit(np.concatenate([told_x, pending]))
        ys = np.concatenate([y, np.full(n_pend, float(np.min(y)))])  # constant liar, cl_min
        if self.prior_mean == "max":
            # The scale of the hyperparameter fit (normalize_y on the told values), but the GP
            # reverts to the worst told value away from the data instead of to their mean.
            scale = float(np.std(y)) or 1.0
            ys = (ys - float(np.max(y))) / scale
        gp = FastStdGPR(
            kernel=kernel,
            optimizer=None,  # hyperparameters stay as fitted on the told points
            normalize_y=self.prior_mean == "mean",
            noise="gaussian",  # the kernel has its WhiteKernel; skopt zeroes it for predictions
        )
        if var_gp is not None:
            unit = (float(np.std(y)) or 1.0) if self.prior_mean == "max" else (
                float(np.std(ys)) or 1.0)
            gp.alpha = np.concatenate([var_gp / unit**2, np.zeros(n_pend)]) + 1e-10
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gp.fit(xs, ys)
        rng = np.random.default_rng(child_seed(self.seed, _KEY_ACQ, n_told, n_pend))
        acq = self.acq_func
        if acq == "gp_hedge":
            # A fresh portfolio has no gains yet, so skopt would pick uniformly among the three.
            acq = ("EI", "LCB", "PI")[int(rng.integers(3))]
        kwargs = {"xi": self.xi, "kappa": self.kappa}
        y_opt = float(np.min(ys))
        if region is None:
            cands = rng.random((self.acq_n_points, self.dim))
            box = [(0.0, 1.0)] * self.dim
        else:
            lo, hi = region
            cands = lo + (hi - lo) * rng.random((self.acq_n_points, self.dim))
            box = list(zip(lo.tolist(), hi.tolist(), strict=True))
        values = _gaussian_acquisition(cands, gp, y_opt, acq, acq_func_kwargs=kwargs)
        if self.acq_optimizer == "sampling":
            best = cands[int(np.argmin(values))]
        else:
            starts = cands[np.argsort(values, kind="stable")[: self.acq_n_restarts]]
            found = []
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for x0 in starts:
                    x, f, _ = fmin_l_bfgs_b(
                        gaussian_acquisition_1D,
                        x0,
                        args=(gp, y_opt, acq, kwargs),
                        bounds=box,
                        approx_grad=False,
                        maxiter=20,
                    )
                    found.append((float(np.ravel(f)[0]), x))
            best = min(found, key=lambda r: r[0])[1]
        best = np.clip(best, 0.0, 1.0)
        if self.prior_mean == "max":
            self._last = (gp, best, told_y, float(np.max(y)), float(np.std(y)) or 1.0)
        else:  # normalize_y: the GP's predictions are already in transformed units
            self._last = (gp, best, told_y, 0.0, 1.0)
        theta = LOWER + (UPPER - LOWER) * best
        return np.clip(np.asarray(theta, dtype=np.float64), LOWER, UPPER)


def _local_subset(
    unit_x: np.ndarray, y: np.ndarray, size: int
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The local model's points and trust region (module docstring, "Scaling").

    ``unit_x`` (n, dim) in [0, 1]^dim and ``y`` (n,) in canonical order -> indices of the
    ``size`` points nearest the incumbent (the lowest ``y``, the first in canonical order on a
    tie; distance ties also go to the first), and the region ``(lo, hi)``, each (dim,): their
    bounding box widened by ``LOCAL_MARGIN`` of its width on each side, clipped to [0, 1].
    """
    best = unit_x[int(np.argmin(y))]
    dist = np.sum((unit_x - best) ** 2, axis=1)
    keep = np.sort(np.argsort(dist, kind="stable")[:size])
    lo, hi = unit_x[keep].min(axis=0), unit_x[keep].max(axis=0)
    pad = LOCAL_MARGIN * (hi - lo)
    return keep, (np.clip(lo - pad, 0.0, 1.0), np.clip(hi + pad, 0.0, 1.0))


def _neighbour_region(unit_x: np.ndarray, y: np.ndarray, k: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``local_region="neighbours"``: the cube ``(lo, hi)`` centred on the incumbent (the
    lowest ``y``, the first on a tie) with half side its Euclidean distance to the ``k``-th
    nearest other told point, within ``LOCAL_HALF_WIDTH``, clipped to [0, 1]^dim.

    Unlike the bounding box of the 100 nearest points, which in 6-D spans most of the space
    whatever the campaign has learnt, this region shrinks as the told points gather around
    the incumbent (the data's own measure of convergence, so no success/failure counters that
    depend on the order of tells, as TuRBO's side length does).
    """
    best = unit_x[int(np.argmin(y))]
    dist = np.sort(np.sqrt(np.sum((unit_x - best) ** 2, axis=1)))
    half = float(np.clip(dist[min(k, len(dist) - 1)], *LOCAL_HALF_WIDTH))
    return np.clip(best - half, 0.0, 1.0), np.clip(best + half, 0.0, 1.0)


@functools.lru_cache(maxsize=256)
def _initial_design(generator: str, seed: int, n: int, d: int) -> np.ndarray:
    """The initial design, shape (n, d) in [-1, 1]^d, read-only.

    Cached because a campaign rebuilds its strategy before every ask, and the optimised Latin
    hypercube is not free: 0.04 s for 10 points in 6-D, 2.7 s for 3 (random-cd struggles).
    """
    if n == 0:
        unit = np.zeros((0, d))
    elif generator == "lhs":
        rng = child_seed(seed, _KEY_DESIGN)
        unit = qmc.LatinHypercube(d=d, optimization="random-cd", rng=rng).random(n)
    elif generator == "sobol":
        with warnings.catch_warnings():
            # Sobol balance needs n = 2^k; the first n points are still well spread.
            warnings.simplefilter("ignore", UserWarning)
            unit = qmc.Sobol(d=d, scramble=True, rng=child_seed(seed, _KEY_DESIGN)).random(n)
    else:
        unit = stream_draws(seed, _KEY_DESIGN, n, d)
    design = LOWER + (UPPER - LOWER) * unit
    design.setflags(write=False)
    return design


def _map_optimizer(
    ls_prior: tuple[float, float] | None, noise_prior: tuple[float, float] | None
) -> Any:
    """A scikit-learn GP ``optimizer``: minimise -log likelihood - log prior with L-BFGS-B.

    The GP's ``theta`` is log([amplitude, length scales (dim), noise]) for
    Constant * Matern + White; each prior is Gaussian in log space (log-normal in the value).
    """

    def optimizer(obj_func: Any, initial_theta: np.ndarray, bounds: np.ndarray) -> Any:
        n = len(initial_theta)
        mu, prec = np.zeros(n), np.zeros(n)
        if ls_prior is not None:
            mu[1 : n - 1] = math.log(ls_prior[0])
            prec[1 : n - 1] = 1.0 / ls_prior[1] ** 2
        if noise_prior is not None:
            mu[n - 1] = math.log(noise_prior[0])
            prec[n - 1] = 1.0 / noise_prior[1] ** 2

        def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
            value, grad = obj_func(theta, eval_gradient=True)
            dev = theta - mu
            return value + 0.5 * float(np.sum(prec * dev**2)), grad + prec * dev

        x, fval, _ = fmin_l_bfgs_b(objective, initial_theta, bounds=bounds)
        return x, fval

    return optimizer


class FastStdGPR(GaussianProcessRegressor):
    """skopt's GP with a faster predictive standard deviation for many query points.

    skopt computes the variance with ``np.einsum("ki,kj,ij->k", K, K, K_inv)``, a naive
    O(k n^2) loop: 0.1-0.2 s for the 10,000 acquisition candidates at n = 100, a third of the
    tell+ask budget. ``sum((K @ K_inv) * K, axis=1)`` is the same quantity through BLAS. Every
    other call (gradients for L-BFGS, covariances) goes to skopt unchanged.
    """

    def predict(
        self,
        X: np.ndarray,
        return_std: bool = False,
        return_cov: bool = False,
        return_mean_grad: bool = False,
        return_std_grad: bool = False,
    ) -> Any:
        plain_std = return_std and not (return_cov or return_mean_grad or return_std_grad)
        if not plain_std or not hasattr(self, "X_train_"):
            return super().predict(
                X,
                return_std=return_std,
                return_cov=return_cov,
                return_mean_grad=return_mean_grad,
                return_std_grad=return_std_grad,
            )
        X = np.asarray(X, dtype=np.float64)
        k_trans = self.kernel_(X, self.X_train_)
        y_mean = self.y_train_std_ * k_trans.dot(self.alpha_) + self.y_train_mean_
        y_var = self.kernel_.diag(X) - np.sum(k_trans.dot(self.K_inv_) * k_trans, axis=1)
        y_var = np.maximum(y_var, 0.0) * self.y_train_std_**2  # round-off can go below 0
        return y_mean, np.sqrt(y_var)


def _to_unit(x: np.ndarray) -> np.ndarray:
    """[-1, 1]^dim -> [0, 1]^dim, the space skopt's GP works in (normalize_dimensions)."""
    return (x - LOWER) / (UPPER - LOWER)


def _check_int(label: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{label} must be an integer >= {minimum}, got {value!r}")


def _check_choice(label: str, value: object, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"unknown {label} {value!r}; choose one of {', '.join(choices)}")


def _check_nonneg(label: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise ValueError(f"{label} must be a number >= 0, got {value!r}")
    return float(value)


def _check_prior(label: str, value: Sequence[float] | None) -> tuple[float, float] | None:
    """None, or a (median > 0, sd > 0) pair of finite numbers (a JSON list is fine)."""
    if value is None:
        return None
    try:
        median, sd = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{label} must be None or a pair (median, sd), got {value!r}") from None
    if not (math.isfinite(median) and math.isfinite(sd) and median > 0 and sd > 0):
        raise ValueError(f"{label} needs a finite median > 0 and sd > 0, got {value!r}")
    return median, sd
