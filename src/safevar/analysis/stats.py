"""Statistics of ``(trials, ...)`` arrays that people can trust: interval estimates, tests of spread.

Pure functions, arrays in, numbers out. Where ``rliable`` has the function (IQM, mean, their stratified bootstrap
intervals, probability of improvement) it is used; the project's own needs are here too: the
across-trial std with a bootstrap interval, the ratio of two stds with its interval, a Brown-Forsythe test that one
spread is smaller than another, and the within-policy std and CVaR of rollout returns.

Conventions:

- A std across trials is the sample std, ``ddof=1`` (:data:`DDOF`), everywhere in this module and in
  ``safevar report``. (The ``across_trial_std*`` fields of the tabular ``summary.json`` keep the paper's
  population std, ``ddof=0``, so that the reproduced numbers stay what they were; with 50 trials the two differ
  by a factor sqrt(50/49), 1%.)
- A statistic of ``x[trials, K]`` that is a std is the std across trials of each column, averaged over the
  columns: for ``K`` episodes this is the paper's band width, for ``K = 1`` the plain std.
- Intervals are bias-corrected percentile bootstrap intervals over trials (Efron 1981; 95% by default), from a
  seeded generator: the same input and seed give the same interval. The correction matters for spreads: a
  resample repeats trials, so the resampled stds sit below the sample std (for the mean of many column stds the
  plain percentile interval can end just above the point estimate); the bias-corrected percentiles recentre the
  interval on the estimate. For a mean the correction is nil.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import statistics
from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from safevar.analysis.risk import cvar

DDOF = 1
REPS = 2000
CONFIDENCE = 0.95


@dataclasses.dataclass(frozen=True)
class Estimate:
    """A point estimate with its interval ``[low, high]``."""

    value: float
    low: float
    high: float

    def text(self, digits: int = 2) -> str:
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def _trials(x: ArrayLike) -> NDArray[np.float64]:
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"expected (trials,) or (trials, K), got shape {x.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"needs at least 2 trials, got {x.shape[0]}")
    return x


def spread(x: ArrayLike) -> float:
    """Std across trials (``ddof=1``) of each column of ``x[trials]`` or ``x[trials, K]``, averaged over the
    columns: the paper's band width for ``K`` episodes, the plain sample std for one column."""
    return float(_spread_stat(_trials(x)[None])[0])


def _resample(x: NDArray[np.float64], reps: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """``reps`` bootstrap resamples of the trials axis: ``[reps, trials, K]``."""
    idx = rng.integers(0, x.shape[0], size=(reps, x.shape[0]))
    return x[idx]


def _interval(samples: NDArray[np.float64], confidence: float, point: float) -> tuple[float, float]:
    """The bias-corrected percentile interval: the percentiles ``Phi(2 z0 -+ z)`` of the bootstrap samples, with
    ``z0 = Phi^-1(fraction of samples below the point estimate)`` and ``z = Phi^-1(1 - (1 - confidence) / 2)``;
    ``z0 = 0`` gives the plain percentile interval. NaN samples are dropped; with none left, or a non-finite point,
    the interval is NaN. Infinite samples (a ratio over a resample with no spread) stay, at their end of the
    order: a percentile that falls among them is infinite, an unbounded end."""
    normal = statistics.NormalDist()
    samples = samples[~np.isnan(samples)]
    n = samples.size
    if n == 0 or not math.isfinite(point):  # e.g. trials too short to have finished an episode: no interval
        return float("nan"), float("nan")
    below = (np.count_nonzero(samples < point) + 0.5 * np.count_nonzero(samples == point)) / n
    z0 = normal.inv_cdf(min(max(below, 1 / (n + 1)), n / (n + 1)))
    z = normal.inv_cdf(1 - (1 - confidence) / 2)
    low, high = _percentiles(samples, [100 * normal.cdf(2 * z0 - z), 100 * normal.cdf(2 * z0 + z)])
    return float(low), float(high)


def _percentiles(samples: NDArray[np.float64], q: list[float]) -> NDArray[np.float64]:
    """``np.percentile(samples, q)`` (linear interpolation), and ``inf`` where a percentile's upper neighbour in the
    order is ``inf`` (numpy's interpolation towards an infinite sample can give NaN there)."""
    upper = np.sort(samples)[np.ceil(np.asarray(q, float) / 100 * (samples.size - 1)).astype(int)]
    with np.errstate(invalid="ignore"):
        return np.where(np.isposinf(upper), np.inf, np.percentile(samples, q))


def bootstrap(
    x: ArrayLike,
    statistic: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    *,
    reps: int = REPS,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> Estimate:
    """Bias-corrected percentile bootstrap over trials of ``statistic``, a function of ``[..., trials, K]`` over its trials axis
    (axis -2) that returns one value per leading index."""
    x = _trials(x)
    point = float(statistic(x[None])[0])
    samples = statistic(_resample(x, reps, np.random.default_rng(seed)))
    return Estimate(point, *_interval(samples, confidence, point))


def _spread_stat(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.std(x, axis=-2, ddof=DDOF).mean(axis=-1)


def _resampled_spreads(x: NDArray[np.float64], reps: int, rng: np.random.Generator) -> NDArray[np.float64]:
    """:func:`spread` of ``reps`` resamples of ``x[trials, K]``, each scaled by ``sqrt(n / (n - 1))``: a resample
    of ``n`` trials drawn with replacement has an expected sample variance ``(n - 1) / n`` times the data's (it
    repeats trials), and without the factor every interval of a spread would sit low."""
    n = x.shape[0]
    return _spread_stat(_resample(x, reps, rng)) * math.sqrt(n / (n - 1))


def std_interval(
    x: ArrayLike, *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = 0
) -> Estimate:
    """The across-trial std of ``x[trials]`` or ``x[trials, K]`` (:func:`spread`) with a bootstrap interval."""
    x = _trials(x)
    point = spread(x)
    samples = _resampled_spreads(x, reps, np.random.default_rng(seed))
    return Estimate(point, *_interval(samples, confidence, point))


def _rounding(*groups: ArrayLike) -> float:
    """A spread below this is rounding, not data: a thousand machine epsilons of the largest input magnitude."""
    return 1e3 * float(np.finfo(float).eps) * max(float(np.max(np.abs(g))) for g in groups)


def std_ratio(
    x: ArrayLike, y: ArrayLike, *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = 0
) -> Estimate:
    """``spread(y) / spread(x)`` with a bootstrap interval (the two groups resampled independently): below 1 when
    ``y`` spreads less than ``x``."""
    x, y = _trials(x), _trials(y)
    rng = np.random.default_rng(seed)
    point = spread(y) / spread(x)
    sy, sx = _resampled_spreads(y, reps, rng), _resampled_spreads(x, reps, rng)
    # A resample that repeats one trial has no spread; rounding can leave its std a few bits above 0 (the mean of
    # three equal numbers need not be that number), which would make the ratio ~1e15 instead of infinite. Spreads
    # below the inputs' rounding count as 0: the ratio over one is infinite (kept, so that with few trials the
    # upper end of the interval can be unbounded) and 0 / 0 is NaN (dropped).
    tiny = _rounding(x, y)
    sy, sx = np.where(sy > tiny, sy, 0.0), np.where(sx > tiny, sx, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        samples = sy / sx
    return Estimate(float(point), *_interval(samples, confidence, float(point)))


@dataclasses.dataclass(frozen=True)
class SpreadTest:
    """Brown-Forsythe test of equal spread, and its one-sided form 'y spreads less than x'."""

    statistic: float  # the Brown-Forsythe F (Levene's test with medians) on the per-trial deviations
    p_two_sided: float  # H1: the spreads differ
    p_less: float  # H1: y spreads less than x


def deviations(x: ArrayLike) -> NDArray[np.float64]:
    """Per trial: the absolute deviation from the median across trials, averaged over the columns of
    ``x[trials, K]``; for ``K = 1`` these are Brown-Forsythe's ``z_i = |x_i - median(x)|``."""
    x = _trials(x)
    return np.abs(x - np.median(x, axis=0)).mean(axis=1)


def brown_forsythe(x: ArrayLike, y: ArrayLike) -> SpreadTest:
    """Brown-Forsythe test on two groups of trials: a two-sample t test on :func:`deviations` (for two groups the
    Brown-Forsythe F is this t squared), two-sided and one-sided (``y`` has the smaller deviations).

    Trials are independent, so each trial gives one deviation even when ``x`` is ``[trials, episodes]``.
    """
    from scipy import stats as sps

    zx, zy = deviations(x), deviations(y)
    nx, ny = zx.size, zy.size
    pooled = (((zx - zx.mean()) ** 2).sum() + ((zy - zy.mean()) ** 2).sum()) / (nx + ny - 2)
    # e.g. two trials per group: their deviations from the median are equal, up to the rounding of the inputs
    if not pooled > _rounding(x, y) ** 2:
        return SpreadTest(float("nan"), float("nan"), float("nan"))
    t = (zx.mean() - zy.mean()) / math.sqrt(pooled * (1 / nx + 1 / ny))
    df = nx + ny - 2
    return SpreadTest(float(t * t), float(2 * sps.t.sf(abs(t), df)), float(sps.t.sf(t, df)))


# ---------------------------------------------------------------------------------------------------- rliable
def _scores(x: ArrayLike) -> NDArray[np.float64]:
    """rliable's layout: ``(runs, tasks)``; one task here."""
    x = np.asarray(x, dtype=float)
    return x.reshape(-1, 1) if x.ndim == 1 else x


def _rliable():
    try:
        from rliable import library, metrics
    except ModuleNotFoundError as exc:
        raise ModuleNotFoundError("rliable is needed: pip install 'safevar[stats]'", name="rliable") from exc
    return library, metrics


@contextlib.contextmanager
def _seeded_rliable(seed: int):
    """rliable 1.2 draws its resamples from numpy's global generator (the ``random_state`` it passes on to arch is
    not used for them), so its intervals are made reproducible by seeding that generator here and restoring its
    state afterwards."""
    state = np.random.get_state()  # noqa: NPY002 - rliable samples from the global generator
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def interval_estimates(
    scores: Mapping[str, ArrayLike], *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = 0
) -> dict[str, dict[str, Estimate]]:
    """IQM and mean of each group's per-trial scores with stratified bootstrap intervals (rliable)."""
    library, metrics = _rliable()
    data = {k: _scores(v) for k, v in scores.items()}
    out: dict[str, dict[str, Estimate]] = {k: {} for k in data}
    for name, func in (("iqm", metrics.aggregate_iqm), ("mean", metrics.aggregate_mean)):
        with _seeded_rliable(seed):
            points, intervals = library.get_interval_estimates(
                data, lambda s, f=func: np.array([f(s)]), reps=reps, confidence_interval_size=confidence
            )
        for key in data:
            out[key][name] = Estimate(
                float(points[key][0]), float(intervals[key][0, 0]), float(intervals[key][1, 0])
            )
    return out


def probability_of_improvement(
    x: ArrayLike, y: ArrayLike, *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = 0
) -> Estimate:
    """P(a trial of ``y`` scores above a trial of ``x``) (ties count half), with its bootstrap interval."""
    library, metrics = _rliable()
    data = {"pair": [_scores(y), _scores(x)]}
    with _seeded_rliable(seed):
        points, intervals = library.get_interval_estimates(
            data, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=reps,
            confidence_interval_size=confidence,
        )  # fmt: skip
    return Estimate(float(points["pair"][0]), float(intervals["pair"][0, 0]), float(intervals["pair"][1, 0]))


def performance_profiles(
    scores: Mapping[str, ArrayLike],
    taus: ArrayLike,
    *,
    reps: int = REPS,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
    """Per group: the fraction of trials scoring above each ``tau`` and its bootstrap band ``(profile, low,
    high)``. (rliable's ``create_performance_profile`` computes the same profile; this one resamples with its own
    seeded generator, like :func:`std_interval`.)"""
    taus = np.asarray(taus, dtype=float)
    out = {}
    for key, values in scores.items():
        x = _scores(values)[:, 0]
        idx = np.random.default_rng(seed).integers(0, x.size, size=(reps, x.size))
        samples = (x[idx][:, :, None] > taus).mean(axis=1)  # [reps, taus]
        tail = 100 * (1 - confidence) / 2
        low, high = np.percentile(samples, [tail, 100 - tail], axis=0)
        out[key] = ((x[:, None] > taus).mean(axis=0), low, high)
    return out


# ---------------------------------------------------------------------------------------------------- rollouts
@dataclasses.dataclass(frozen=True)
class WithinPolicy:
    """Risk of each final policy from its own rollouts, averaged over trials."""

    std: Estimate  # mean over trials of the std (ddof=1) of a trial's rollout returns
    cvar: Estimate  # mean over trials of the CVaR(alpha) of a trial's rollout returns
    alpha: float


def within_policy(
    returns: ArrayLike, alpha: float = 0.1, *, reps: int = REPS, confidence: float = CONFIDENCE, seed: int = 0
) -> WithinPolicy:
    """Within-policy return std and CVaR of ``returns[trials, episodes]`` (test rollouts of each final policy),
    each a mean over trials with a bootstrap interval over trials."""
    returns = np.asarray(returns, dtype=float)
    if returns.ndim != 2 or returns.shape[1] < 2:
        raise ValueError(f"returns must be [trials, episodes >= 2], got {returns.shape}")
    per_std = returns.std(axis=1, ddof=DDOF)
    per_cvar = np.array([cvar(r, alpha) for r in returns])

    def mean(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return x.mean(axis=(-2, -1))

    return WithinPolicy(
        bootstrap(per_std, mean, reps=reps, confidence=confidence, seed=seed),
        bootstrap(per_cvar, mean, reps=reps, confidence=confidence, seed=seed),
        alpha,
    )


def mean_band(
    curves: ArrayLike, *, reps: int = 500, confidence: float = CONFIDENCE, seed: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per column of ``curves[trials, T]``: the mean across trials and its bootstrap interval (a learning curve's
    band). NaN columns (no episode ended yet) stay NaN."""
    x = np.asarray(curves, dtype=float)
    idx = np.random.default_rng(seed).integers(0, x.shape[0], size=(reps, x.shape[0]))
    samples = x[idx].mean(axis=1)  # [reps, T]
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(samples, [tail, 100 - tail], axis=0)
    return x.mean(axis=0), low, high


def describe_p(p: float) -> str:
    if not math.isfinite(p):
        return "p = n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


@dataclasses.dataclass(frozen=True)
class RiskReturn:
    """Risk and return of the final policies of a point, from ``returns[trials, episodes]`` of test rollouts.

    Each is a per-trial figure averaged over the trials, with a bias-corrected bootstrap interval over trials:
    ``mean`` (the test return), ``within_std`` (its std within a policy, ddof 1), ``cvar`` (CVaR at ``alpha``),
    ``mean_variance`` (``J = mean - mv_lambda * var``, var the within-policy variance; None without a lambda) and
    ``sharpe`` (``mean / within_std``, no risk-free rate); ``across_std`` is the std across trials of the trials'
    mean test returns (:func:`std_interval`)."""

    mean: Estimate
    within_std: Estimate
    cvar: Estimate
    sharpe: Estimate
    across_std: Estimate
    mean_variance: Estimate | None
    mv_lambda: float | None
    alpha: float


def risk_return(
    returns: ArrayLike,
    mv_lambda: float | None = None,
    alpha: float = 0.1,
    *,
    reps: int = REPS,
    confidence: float = CONFIDENCE,
    seed: int = 0,
) -> RiskReturn:
    """:class:`RiskReturn` of ``returns[trials >= 2, episodes >= 2]``."""
    returns = np.asarray(returns, dtype=float)
    if returns.ndim != 2 or returns.shape[0] < 2 or returns.shape[1] < 2:
        raise ValueError(f"returns must be [trials >= 2, episodes >= 2], got {returns.shape}")
    if mv_lambda is not None and not (math.isfinite(mv_lambda) and mv_lambda >= 0):
        raise ValueError(f"mv_lambda must be a finite number >= 0, got {mv_lambda}")
    means = returns.mean(axis=1)
    stds = returns.std(axis=1, ddof=DDOF)
    spread_out = bool((stds > 0).all())  # a trial with one return repeated has no Sharpe ratio
    sharpe = means / np.where(stds > 0, stds, 1.0)
    per_cvar = np.array([cvar(r, alpha) for r in returns])

    def average(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return x.mean(axis=(-2, -1))

    def estimate(per_trial: NDArray[np.float64]) -> Estimate:
        return bootstrap(per_trial, average, reps=reps, confidence=confidence, seed=seed)

    return RiskReturn(
        mean=estimate(means),
        within_std=estimate(stds),
        cvar=estimate(per_cvar),
        sharpe=estimate(sharpe) if spread_out else Estimate(math.nan, math.nan, math.nan),
        across_std=std_interval(means, reps=reps, confidence=confidence, seed=seed),
        mean_variance=None if mv_lambda is None else estimate(means - mv_lambda * stds**2),
        mv_lambda=mv_lambda,
        alpha=alpha,
    )
