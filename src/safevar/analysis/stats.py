"""Statistics of ``(trials, ...)`` arrays that people can trust: interval estimates, tests of spread.

Pure functions, arrays in, numbers out. Where ``rliable`` has the function (IQM, mean, their stratified bootstrap
intervals, probability of improvement) it is used; the project's own needs are here too: the
across-trial std with a bootstrap interval, the ratio of two stds with its interval, a Brown-Forsythe test that one
spread is smaller than another, the power of those spread tests (the smallest cut of the spread they detect
with 80% power, simulated from the data's own shape, and by normal theory), and the within-policy std and CVaR
of rollout returns.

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
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from threadpoolctl import threadpool_limits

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
    """IQM and mean of each group's per-trial scores with stratified bootstrap intervals (rliable). Each group
    draws its resamples from its own generator seeded with ``seed``, so that equal scores get equal intervals,
    whichever groups stand beside them."""
    library, metrics = _rliable()
    data = {k: _scores(v) for k, v in scores.items()}
    out: dict[str, dict[str, Estimate]] = {k: {} for k in data}
    for name, func in (("iqm", metrics.aggregate_iqm), ("mean", metrics.aggregate_mean)):
        for key, group in data.items():
            with _seeded_rliable(seed):
                points, intervals = library.get_interval_estimates(
                    {key: group},
                    lambda s, f=func: np.array([f(s)]),
                    reps=reps,
                    confidence_interval_size=confidence,
                )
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


# ---------------------------------------------------------------------------------------------------- power
ALPHA = 0.05
POWER = 0.8
SIMULATIONS = 1000
POWER_REPS = 500  # bootstrap resamples per simulated experiment (the interval's end, not its digits, matters)
SPREAD_TESTS = ("brown_forsythe", "bootstrap", "f_test")


def pooled_residuals(*groups: ArrayLike) -> NDArray[np.float64]:
    """The trials of every group, each group centred on its own mean (per column), stacked and scaled to unit
    :func:`spread`: the shape of the data (heavy tails, two modes) without the groups' locations or the scale, to
    draw simulated experiments from."""
    arrays = [_trials(g) for g in groups]
    pool = np.concatenate([a - a.mean(axis=0) for a in arrays])
    scale = spread(pool)
    if not scale > _rounding(*arrays):
        raise ValueError("the pooled data have no spread: there is no shape to simulate from")
    return pool / scale


def detection_thresholds(
    pool: ArrayLike,
    n_baseline: int,
    n_treated: int,
    test: str = "brown_forsythe",
    *,
    alpha: float = ALPHA,
    confidence: float = CONFIDENCE,
    simulations: int = SIMULATIONS,
    reps: int = POWER_REPS,
    seed: int = 0,
) -> NDArray[np.float64]:
    """Per simulated experiment, the largest std ratio at which ``test`` still finds "the treated arm spreads
    less than the baseline": the power at a ratio ``r`` is the fraction of thresholds above ``r``.

    An experiment draws ``n_baseline`` and ``n_treated`` trials with replacement from ``pool`` (e.g.
    :func:`pooled_residuals`) and scales the treated arm by ``r``, so that its population spread is ``r`` times
    the baseline's. Each test's verdict depends on ``r`` through one statistic that falls as ``r`` rises, so one
    draw gives the verdict at every ``r``: the threshold is where it changes. ``test`` is

    - ``"brown_forsythe"``: :func:`brown_forsythe`'s one-sided p-value below ``alpha`` (its t statistic falls
      with ``r``; the threshold is found by bisection to machine precision);
    - ``"bootstrap"``: the upper end of :func:`std_ratio`'s ``confidence`` interval (``reps`` resamples) below 1;
      the interval scales with ``r``, so the threshold is 1 / its upper end at ``r = 1``;
    - ``"f_test"``: the one-sided F test of variances, ``s_t^2 / s_b^2`` below the ``alpha`` quantile of
      ``F(n_treated - 1, n_baseline - 1)``; exact for normal data only, here to check the simulation against
      :func:`f_test_power`.

    The draws come from a generator seeded with ``seed``: the same input and seed give the same thresholds.
    """
    from scipy import stats as sps

    if test not in SPREAD_TESTS:
        raise ValueError(f"test must be one of {', '.join(SPREAD_TESTS)}, got {test!r}")
    if min(n_baseline, n_treated) < 2:
        raise ValueError(f"each arm needs at least 2 trials, got {n_baseline} and {n_treated}")
    pool = _trials(pool)
    base, treated, seeds = simulated_experiments(pool, n_baseline, n_treated, simulations, seed)
    if test == "brown_forsythe":
        return _brown_forsythe_thresholds(base, treated, alpha, _rounding(pool))
    if test == "f_test":
        if pool.shape[1] != 1:
            raise ValueError("the F test takes one score per trial")
        critical = sps.f.ppf(alpha, n_treated - 1, n_baseline - 1)
        with np.errstate(divide="ignore", invalid="ignore"):  # an arm with no spread: 0 or inf, 0 / 0 NaN
            variances = treated[..., 0].var(axis=1, ddof=1) / base[..., 0].var(axis=1, ddof=1)
            return np.nan_to_num(np.sqrt(critical / variances), nan=0.0)
    with threadpool_limits(limits=1, user_api="blas"):  # small products: threads only wait for each other
        upper = np.array(
            [
                _ratio_upper_end(b, t, reps, confidence, int(s))
                for b, t, s in zip(base, treated, seeds, strict=True)
            ]
        )
    with np.errstate(divide="ignore"):
        return np.where(upper > 0, 1 / upper, 0.0)  # an unbounded (inf) or undefined (NaN) end: never below 1


def simulated_experiments(
    pool: ArrayLike, n_baseline: int, n_treated: int, simulations: int = SIMULATIONS, seed: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """The experiments of :func:`detection_thresholds` at ratio 1: ``simulations`` baseline arms
    ``[simulations, n_baseline, K]`` and treated arms ``[simulations, n_treated, K]`` drawn with replacement from
    the trials of ``pool``, and a bootstrap seed per experiment."""
    pool = _trials(pool)
    rng = np.random.default_rng(seed)
    base = pool[rng.integers(0, pool.shape[0], size=(simulations, n_baseline))]
    treated = pool[rng.integers(0, pool.shape[0], size=(simulations, n_treated))]
    return base, treated, rng.integers(0, 2**63 - 1, size=simulations)


def _brown_forsythe_thresholds(
    base: NDArray[np.float64], treated: NDArray[np.float64], alpha: float, tiny: float
) -> NDArray[np.float64]:
    """:func:`detection_thresholds` of the Brown-Forsythe test. The treated arm scaled by ``r`` has deviations
    ``r z``, so ``t(r) = (mean z_b - r mean z_t) / sqrt((S_b + r^2 S_t) / df * (1 / n_b + 1 / n_t))`` (``S`` the
    sums of squared deviations from their means), which falls with ``r`` while it is positive."""
    from scipy import stats as sps

    def arm(x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        z = np.abs(x - np.median(x, axis=1, keepdims=True)).mean(axis=2)  # deviations(), per simulation
        return z.mean(axis=1), ((z - z.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)

    (mean_b, sum_b), (mean_t, sum_t) = arm(base), arm(treated)
    n_b, n_t = base.shape[1], treated.shape[1]
    df = n_b + n_t - 2
    critical = sps.t.isf(alpha, df)

    def t(r: NDArray[np.float64]) -> NDArray[np.float64]:
        pooled = (sum_b + r * r * sum_t) / df
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(
                pooled > tiny**2, (mean_b - r * mean_t) / np.sqrt(pooled * (1 / n_b + 1 / n_t)), -np.inf
            )

    # t(r) <= 0 beyond mean_b / mean_t; a treated arm with no deviations is detected at every r, or never
    with np.errstate(divide="ignore", invalid="ignore"):
        high = np.where(mean_t > 0, mean_b / mean_t, np.inf)
    detected_at_zero = t(np.zeros_like(mean_b)) > critical
    unbounded = detected_at_zero & ~np.isfinite(high)
    low, high = np.zeros_like(mean_b), np.where(np.isfinite(high), high, 1.0)
    for _ in range(64):
        middle = (low + high) / 2
        above = t(middle) > critical
        low, high = np.where(above, middle, low), np.where(above, high, middle)
    return np.where(unbounded, np.inf, np.where(detected_at_zero, low, 0.0))


def _ratio_upper_end(
    x: NDArray[np.float64], y: NDArray[np.float64], reps: int, confidence: float, seed: int
) -> float:
    """The upper end of ``std_ratio(x, y, reps=reps, confidence=confidence, seed=seed)``, equal to it up to
    rounding: the same resamples, their spreads from resample counts by matrix products (``sum c x`` and ``sum c
    x^2``) rather than by indexing (fast for many columns)."""
    rng = np.random.default_rng(seed)
    index_y = rng.integers(0, y.shape[0], size=(reps, y.shape[0]))  # std_ratio resamples y first
    index_x = rng.integers(0, x.shape[0], size=(reps, x.shape[0]))

    def spreads(a: NDArray[np.float64], index: NDArray[np.float64]) -> NDArray[np.float64]:
        n = a.shape[0]
        rows = (index + n * np.arange(reps)[:, None]).ravel()
        counts = np.bincount(rows, minlength=reps * n).reshape(reps, n).astype(float)
        first, second = counts @ a, counts @ (a * a)
        variance = np.maximum(second - first * first / n, 0.0) / (n - 1)
        return np.sqrt(variance).mean(axis=1) * math.sqrt(n / (n - 1))

    tiny = _rounding(x, y)
    sy, sx = spreads(y, index_y), spreads(x, index_x)
    sy, sx = np.where(sy > tiny, sy, 0.0), np.where(sx > tiny, sx, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        samples = sy / sx
    base = spread(x)  # a simulated arm can repeat one trial: no spread, no ratio, nothing detected
    return _interval(samples, confidence, spread(y) / base if base > tiny else math.nan)[1]


def spread_power(
    ratio: float,
    pool: ArrayLike,
    n_baseline: int,
    n_treated: int,
    test: str = "brown_forsythe",
    **simulation: Any,
) -> float:
    """The probability that ``test`` finds the lower spread when the treated arm's std is ``ratio`` times the
    baseline's: the fraction of :func:`detection_thresholds` above ``ratio`` (``simulation``: their keywords)."""
    return float(np.mean(detection_thresholds(pool, n_baseline, n_treated, test, **simulation) > ratio))


def detectable_ratio(
    pool: ArrayLike,
    n_baseline: int,
    n_treated: int,
    test: str = "brown_forsythe",
    *,
    power: float = POWER,
    **simulation: Any,
) -> float:
    """The smallest cut of the spread that ``test`` finds with probability ``power``: the largest std ratio
    (treated / baseline) below which the simulated power is at least ``power`` (0 when no cut is found that
    often). ``simulation``: the keywords of :func:`detection_thresholds`."""
    return _detectable(detection_thresholds(pool, n_baseline, n_treated, test, **simulation), power)


def _detectable(thresholds: NDArray[np.float64], power: float) -> float:
    if not 0 < power <= 1:
        raise ValueError(f"power must lie in (0, 1], got {power}")
    thresholds = np.sort(thresholds)
    # at ratios just below the k-th smallest threshold, the fraction above is (size - k) / size
    return float(thresholds[thresholds.size - math.ceil(power * thresholds.size - 1e-9)])


def trials_needed(
    ratio: float,
    pool: ArrayLike,
    test: str = "brown_forsythe",
    *,
    power: float = POWER,
    most: int = 100_000,
    **simulation: Any,
) -> int:
    """The fewest trials per arm (both arms the same size) at which ``test`` finds a std ratio of ``ratio`` with
    probability ``power`` (:func:`detectable_ratio` at least ``ratio``); a search over n, each n simulated with
    the same seed. Raises ValueError if ``most`` trials per arm do not suffice."""
    if not 0 < ratio < 1:
        raise ValueError(f"ratio must lie between 0 and 1, got {ratio}")

    def enough(n: int) -> bool:
        return detectable_ratio(pool, n, n, test, power=power, **simulation) >= ratio

    low, high = 2, 4
    while not enough(high):
        if high >= most:
            raise ValueError(f"more than {most} trials per arm are needed to detect a std ratio of {ratio}")
        low, high = high, min(2 * high, most)
    while high - low > 1:  # enough(high), and low is 2 or not enough
        middle = (low + high) // 2
        low, high = (low, middle) if enough(middle) else (middle, high)
    return low if enough(low) else high


# --------------------------------------------------------------------------------------- power, normal theory
def f_test_power(ratio: float, n_baseline: int, n_treated: int, *, alpha: float = ALPHA) -> float:
    """Power of the one-sided F test of "the treated arm has the smaller variance" on normal data with std ratio
    ``ratio``: ``s_t^2 / s_b^2 ~ ratio^2 F(n_t - 1, n_b - 1)``, rejected below the F's ``alpha`` quantile ``f``,
    so the power is ``P(F < f / ratio^2)``."""
    from scipy import stats as sps

    dfs = (n_treated - 1, n_baseline - 1)
    return float(sps.f.cdf(sps.f.ppf(alpha, *dfs) / ratio**2, *dfs))


def f_test_detectable_ratio(
    n_baseline: int, n_treated: int, *, alpha: float = ALPHA, power: float = POWER
) -> float:
    """The std ratio the one-sided F test detects with probability ``power`` on normal data (the most powerful
    test there): ``sqrt(F_alpha / F_power)``, quantiles of ``F(n_t - 1, n_b - 1)``."""
    from scipy import stats as sps

    dfs = (n_treated - 1, n_baseline - 1)
    return float(math.sqrt(sps.f.ppf(alpha, *dfs) / sps.f.ppf(power, *dfs)))


def normal_detectable_ratio(
    n_baseline: int,
    n_treated: int,
    test: str = "brown_forsythe",
    *,
    alpha: float = ALPHA,
    power: float = POWER,
    confidence: float = CONFIDENCE,
) -> float:
    """The large-sample normal-theory counterpart of :func:`detectable_ratio` for one normal score per trial.

    - ``"brown_forsythe"``: the deviations ``|x - median|`` of ``N(0, s^2)`` have mean ``s sqrt(2 / pi)`` and
      variance ``s^2 (1 - 2 / pi)``; the t statistic is taken as normal, with the pooled variance in its
      denominator and the true one in its spread: power ``Phi((d - t_c se_pooled) / se)``, solved for the ratio;
    - ``"bootstrap"``: ``log(s_t / s_b)`` is normal with variance ``1 / (2 (n_t - 1)) + 1 / (2 (n_b - 1))``, and
      the interval's upper end lies below 1 when it is below ``-z se``: ``exp(-(z + z_power) se)``;
    - ``"f_test"``: :func:`f_test_detectable_ratio`, exact.

    0 where no ratio is detected that often."""
    from scipy import optimize
    from scipy import stats as sps

    normal = statistics.NormalDist()
    if test == "f_test":
        return f_test_detectable_ratio(n_baseline, n_treated, alpha=alpha, power=power)
    if test == "bootstrap":
        se = math.sqrt(1 / (2 * (n_treated - 1)) + 1 / (2 * (n_baseline - 1)))
        return math.exp(-(normal.inv_cdf(1 - (1 - confidence) / 2) + normal.inv_cdf(power)) * se)
    if test != "brown_forsythe":
        raise ValueError(f"test must be one of {', '.join(SPREAD_TESTS)}, got {test!r}")
    mean, variance = math.sqrt(2 / math.pi), 1 - 2 / math.pi
    df = n_baseline + n_treated - 2
    critical = sps.t.isf(alpha, df)

    def shortfall(r: float) -> float:
        pooled = (
            variance * ((n_baseline - 1) + (n_treated - 1) * r * r) / df * (1 / n_baseline + 1 / n_treated)
        )
        true = variance * (1 / n_baseline + r * r / n_treated)
        return normal.cdf((mean * (1 - r) - critical * math.sqrt(pooled)) / math.sqrt(true)) - power

    if shortfall(0.0) < 0:
        return 0.0
    return float(optimize.brentq(shortfall, 0.0, 1.0, xtol=1e-12))


# ------------------------------------------------------------------------------------ power, for the reports
@dataclasses.dataclass(frozen=True)
class DetectableRatio:
    """What a comparison of two arms could have found: per test, the std ratio (treated / baseline) at or below
    which it finds the lower spread with probability ``power``, simulated from the arms' :func:`pooled_residuals`
    and by normal theory (:func:`normal_detectable_ratio`; None for data of several columns per trial)."""

    n_baseline: int
    n_treated: int
    alpha: float
    confidence: float
    power: float
    simulations: int
    reps: int
    seed: int
    brown_forsythe: float
    bootstrap: float
    brown_forsythe_false_alarms: float  # the simulated rate of "lower" at ratio 1, against alpha
    bootstrap_false_alarms: float  # against (1 - confidence) / 2: the upper end below 1 is a one-sided test
    brown_forsythe_normal: float | None
    bootstrap_normal: float | None
    f_test_normal: float | None

    def trials_text(self, arm: str = "psi") -> str:
        if self.n_baseline == self.n_treated:
            return f"{self.n_baseline} trials per {arm}"
        return f"{self.n_baseline} trials at {arm} = 0 and {self.n_treated} at the other {arm}"

    def sentence(self, arm: str = "psi") -> str:
        """E.g. "with 20 trials per psi this test detects a std ratio of 0.49 or lower with 80% power (...)"."""
        share = f"{100 * self.power:g}%"
        trials = self.trials_text(arm)
        if self.brown_forsythe > 0:
            head = f"with {trials} this test detects a std ratio of {self.brown_forsythe:.2f} or lower with {share} power"
        else:
            head = f"with {trials} this test cannot detect a lower spread with {share} power, however large the cut"
        interval = f"the {100 * self.confidence:g}% interval of the ratio"
        if self.bootstrap > 0:
            boot = f"{interval} ends below 1 with {share} power for a ratio of {self.bootstrap:.2f} or lower"
        else:
            boot = f"{interval} does not end below 1 with {share} power at any ratio"
        alarms = (f"at equal spreads they say 'lower' in {100 * self.brown_forsythe_false_alarms:.1f}% and "
                  f"{100 * self.bootstrap_false_alarms:.1f}% of experiments")  # fmt: skip
        normal = ""
        if self.brown_forsythe_normal is not None:
            normal = (f"; for normal scores {self.brown_forsythe_normal:.2f} and {self.bootstrap_normal:.2f}, and "
                      f"{self.f_test_normal:.2f} for the F test")  # fmt: skip
        return (f"{head} ({boot}; simulated from the two arms' pooled, centred scores, {self.simulations} "
                f"experiments: {alarms}{normal})")  # fmt: skip

    def to_json(self, arm: str = "psi") -> dict[str, Any]:
        return {
            "meaning": f"the std ratio (std at this {arm} / std at {arm} = 0) at or below which the test finds "
            f"the lower spread with probability {self.power:g}",
            "method": "simulation: both arms drawn with replacement from the two arms' trials, each arm centred "
            f"on its mean, pooled and scaled to unit std; the {arm} arm scaled by the ratio",
            "trials": {"baseline": self.n_baseline, arm: self.n_treated},
            "alpha": self.alpha,
            "confidence": self.confidence,
            "power": self.power,
            "simulations": self.simulations,
            "bootstrap_reps": self.reps,
            "seed": self.seed,
            "brown_forsythe": self.brown_forsythe,
            "bootstrap_interval": self.bootstrap,
            "false_alarm_rate": {
                "meaning": "the fraction of the simulated experiments with equal spreads (ratio 1) in which the "
                "test found a lower spread; nominal: alpha for Brown-Forsythe, (1 - confidence) / 2 for the interval",
                "brown_forsythe": self.brown_forsythe_false_alarms,
                "bootstrap_interval": self.bootstrap_false_alarms,
            },
            "normal_theory": {
                "brown_forsythe": self.brown_forsythe_normal,
                "bootstrap_interval": self.bootstrap_normal,
                "f_test": self.f_test_normal,
            },
            "sentence": self.sentence(arm),
        }


def detectable_ratios(
    x: ArrayLike,
    y: ArrayLike,
    *,
    alpha: float = ALPHA,
    confidence: float = CONFIDENCE,
    power: float = POWER,
    simulations: int = SIMULATIONS,
    reps: int = POWER_REPS,
    seed: int = 0,
) -> DetectableRatio | None:
    """:class:`DetectableRatio` of a comparison of ``y`` (treated) with ``x`` (baseline), with their numbers of
    trials, as :func:`brown_forsythe` and :func:`std_ratio` compare them; None when neither arm has any spread
    (there is no shape to simulate from)."""
    x, y = _trials(x), _trials(y)
    if not max(spread(x), spread(y)) > _rounding(x, y):
        return None
    pool = pooled_residuals(x, y)
    n_x, n_y = x.shape[0], y.shape[0]
    keywords = {
        "alpha": alpha,
        "confidence": confidence,
        "simulations": simulations,
        "reps": reps,
        "seed": seed,
    }
    thresholds = {
        test: detection_thresholds(pool, n_x, n_y, test, **keywords)
        for test in ("brown_forsythe", "bootstrap")
    }
    one_column = pool.shape[1] == 1
    normal = {
        test: normal_detectable_ratio(n_x, n_y, test, alpha=alpha, power=power, confidence=confidence)
        if one_column
        else None
        for test in SPREAD_TESTS
    }
    return DetectableRatio(
        n_x, n_y, alpha, confidence, power, simulations, reps, seed,
        brown_forsythe=_detectable(thresholds["brown_forsythe"], power),
        bootstrap=_detectable(thresholds["bootstrap"], power),
        brown_forsythe_false_alarms=float(np.mean(thresholds["brown_forsythe"] > 1)),
        bootstrap_false_alarms=float(np.mean(thresholds["bootstrap"] > 1)),
        brown_forsythe_normal=normal["brown_forsythe"],
        bootstrap_normal=normal["bootstrap"],
        f_test_normal=normal["f_test"],
    )  # fmt: skip


def chance_mean_reaches(
    scores: ArrayLike, bar: float, n: int, *, reps: int = 100_000, seed: int = 0
) -> float:
    """The chance that the mean of ``n`` new trials reaches ``bar`` (``>= bar``), were trials drawn from the
    empirical distribution of ``scores`` (``n`` draws with replacement, ``reps`` times, seeded).

    What a pass/fail bar on a mean of ``n`` trials can tell: when final scores are bimodal (HalfCheetah's slow
    and fast gaits), whether a 10-trial mean clears a bar depends mostly on how many trials land in the fast
    mode, so a method's own earlier trials can pass or fail it by chance. The resampling treats ``scores`` as the
    whole distribution: with few trials, a mode it never saw has chance 0."""
    x = np.asarray(scores, dtype=float)
    if x.ndim != 1 or x.size < 1:
        raise ValueError(f"scores must be a non-empty 1-D array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("scores must be finite")
    if n < 1 or reps < 1:
        raise ValueError(f"n and reps must be >= 1, got n={n}, reps={reps}")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(reps, n))].mean(axis=1)
    return float(np.mean(means >= bar))
