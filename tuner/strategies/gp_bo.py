"""``gp-bo``: Bayesian optimisation with scikit-optimize's Gaussian process (Matern 5/2).

Phases, each a pure function of (seed, options, told pairs, pending points):

1. Initial design: while fewer than ``n_initial_points`` points are told or pending, propose the
   first unused point of a space-filling design generated up front from the seed (Latin
   hypercube optimised for centred discrepancy by default, or scrambled Sobol, or uniform).
2. Fallback: if the design is used up but fewer than ``MIN_TOLD`` points have been told (a big
   first batch), propose uniform draws; a GP cannot be fitted to nothing but pending points.
3. Model: a fresh ``skopt.Optimizer`` per proposal.

   - The kernel hyperparameters (amplitude, 6 length scales, noise) are fitted by maximum
     likelihood on the *told* points only, with ``random_state`` derived from (seed, number
     told). The fit is cached per number told, since told history only grows.
   - The proposal model is the same GP with those hyperparameters fixed, conditioned on the
     told points plus every pending point at the constant-liar value ``min(told values)``
     (skopt's ``cl_min``). The lie pushes the acquisition away from running trials, and
     keeping the lies out of the hyperparameter fit stops them from shrinking the length
     scales. Conditioning with fixed hyperparameters is one Cholesky, so a batch of k points
     costs one likelihood fit plus k acquisition optimisations, not k likelihood fits.
   - The acquisition (EI by default) is maximised by skopt (``acq_optimizer`` "lbfgs": 10,000
     random candidates, then L-BFGS from the best 5), ``random_state`` derived from
     (seed, number told, number pending).

   ``ask(n)`` is n successive single asks, each seeing the previous ones as pending, which is
   what ``Optimizer.ask(n_points=n, strategy="cl_min")`` does, minus its per-point refits.

Differences from a long-lived ``skopt.Optimizer`` with default settings:

- ``gp_hedge`` cannot accumulate its portfolio gains (they depend on every past model, which a
  rebuild would have to refit), so with a fresh optimizer it picks EI, LCB or PI uniformly at
  random (derived seed) at each step.
- ``gp_n_restarts`` defaults to 0 (skopt: 2): the likelihood is maximised once from skopt's
  default hyperparameters. At 100 points each random restart costs ~0.25 s on 2 cores (it
  starts far from the optimum and needs ~90 likelihood evaluations), which alone would break
  the 0.5 s tell+ask budget; on Hartmann-6 one restart did not find better optima.

Cost (benchmarks/bench_strategies.py, 2 cores, other jobs running): tell+ask about 0.15 s at 10
trials and 0.33 s at 100; ``ask(4)`` at 100 about 0.75 s. Two fixes make that possible: BLAS is
limited to one thread inside a proposal, and ``FastStdGPR`` computes the predictive std of the
acquisition candidates through a matrix product instead of skopt's three-operand einsum.
Hartmann-6, EI, seeds 0-7: best after 60 evaluations between -3.18 and -3.32 (min -3.32237).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from scipy.stats import qmc
from skopt import Optimizer
from skopt.learning import GaussianProcessRegressor
from skopt.learning.gaussian_process.kernels import WhiteKernel
from skopt.utils import cook_estimator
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
MIN_TOLD: int = 2
"""Told points needed before the GP is used (fewer: uniform fallback draws)."""

# Stream / key ids for derived seeds; fixed so that stored sessions stay reproducible.
_KEY_DESIGN = 10
_KEY_FALLBACK = 11
_KEY_HYPER = 12
_KEY_ACQ = 13


class GPBOStrategy(Strategy):
    """GP-based Bayesian optimisation (Matern 5/2 + noise, EI) on [-1, 1]^dim."""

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
    ) -> None:
        super().__init__(seed=seed, dim=dim)
        _check_int("n_initial_points", n_initial_points, 0)
        _check_int("acq_n_points", acq_n_points, 1)
        _check_int("acq_n_restarts", acq_n_restarts, 1)
        _check_int("gp_n_restarts", gp_n_restarts, 0)
        _check_choice("initial_point_generator", initial_point_generator, INITIAL_DESIGNS)
        _check_choice("acq_func", acq_func, ACQ_FUNCS)
        _check_choice("acq_optimizer", acq_optimizer, ACQ_OPTIMIZERS)
        self.n_initial_points = n_initial_points
        self.initial_point_generator = initial_point_generator
        self.acq_func = acq_func
        self.acq_optimizer = acq_optimizer
        self.acq_n_points = acq_n_points
        self.acq_n_restarts = acq_n_restarts
        self.gp_n_restarts = gp_n_restarts
        self._dimensions = [(LOWER, UPPER)] * self.dim
        self._design = self._make_design()
        self._kernel_cache: tuple[int, Any] | None = None

    @property
    def initial_design(self) -> np.ndarray:
        """The space-filling initial design, shape (n_initial_points, dim)."""
        return self._design.copy()

    def _make_design(self) -> np.ndarray:
        n, d = self.n_initial_points, self.dim
        if n == 0:
            return np.zeros((0, d))
        rng = child_seed(self.seed, _KEY_DESIGN)
        if self.initial_point_generator == "lhs":
            unit = qmc.LatinHypercube(d=d, optimization="random-cd", rng=rng).random(n)
        elif self.initial_point_generator == "sobol":
            with warnings.catch_warnings():
                # Sobol balance needs n = 2^k; the first n points are still well spread.
                warnings.simplefilter("ignore", UserWarning)
                unit = qmc.Sobol(d=d, scramble=True, rng=rng).random(n)
        else:
            unit = stream_draws(self.seed, _KEY_DESIGN, n, d)
        return LOWER + (UPPER - LOWER) * unit

    def _propose(self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray) -> np.ndarray:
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

    def _fixed_kernel(self, told_x: np.ndarray, told_y: np.ndarray) -> Any:
        """Kernel with hyperparameters fitted on the told points (cached per count)."""
        n = told_x.shape[0]
        if self._kernel_cache is not None and self._kernel_cache[0] == n:
            return self._kernel_cache[1]
        # cook_estimator("GP") is skopt's default surrogate: Constant * Matern(nu=2.5) with
        # per-dimension length scales, a fitted WhiteKernel noise and normalize_y=True.
        est = cook_estimator(
            "GP",
            space=self._dimensions,
            random_state=child_seed(self.seed, _KEY_HYPER, n),
            n_restarts_optimizer=self.gp_n_restarts,
        )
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
        gp = FastStdGPR(
            kernel=self._fixed_kernel(told_x, told_y),
            optimizer=None,  # hyperparameters stay as fitted on the told points
            normalize_y=True,
            noise="gaussian",  # the kernel has its WhiteKernel; skopt zeroes it for predictions
        )
        opt = Optimizer(
            self._dimensions,
            base_estimator=gp,
            n_initial_points=0,
            acq_func=self.acq_func,
            acq_optimizer=self.acq_optimizer,
            acq_optimizer_kwargs={
                "n_points": self.acq_n_points,
                "n_restarts_optimizer": self.acq_n_restarts,
                "n_jobs": 1,
            },
            random_state=child_seed(self.seed, _KEY_ACQ, told_x.shape[0], pending.shape[0]),
        )
        lie = float(np.min(told_y))  # constant liar, cl_min
        xs = np.concatenate([told_x, pending])
        ys = np.concatenate([told_y, np.full(pending.shape[0], lie)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # skopt warns when it replaces a duplicate
            opt.tell(xs.tolist(), ys.tolist())
            theta = opt.ask()
        return np.clip(np.asarray(theta, dtype=np.float64), LOWER, UPPER)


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
