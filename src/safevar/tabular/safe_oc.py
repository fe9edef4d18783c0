"""Tabular Safe Option-Critic (paper section 4, equations 4-7), built on the Option-Critic of Bacon et al. (2017).

``W`` options, each with a softmax intra-option policy ``pi(a|s, w) = softmax(theta[s, w] / temperature)`` and a
sigmoid termination ``beta(s, w) = sigmoid(nu[s, w])``, and a policy over options ``mu(w|s)``. Everything is a table
over the augmented state ``z = (s, w)``.

Critics (one step, updated every transition ``s, w, a -> r, s'``):

- ``U(s', w) = (1 - beta(s', w)) Q_Omega(s', w) + beta(s', w) V(s')``, the value of arriving in ``s'`` with ``w``.
- Intra-option Q-learning: ``Q_Omega(s, w)`` and ``Q_U(s, w, a)`` move toward ``r + gamma * U(s', w)``.
- Variance critic (eq. 4): ``sigma(s, w, a)`` moves toward ``delta_t^2 + gamma_bar * U_sigma(s', w)`` with
  ``U_sigma(s', w) = (1 - beta(s', w)) sigma_Omega(s', w) + beta(s', w) sigma_V(s')``,
  ``sigma_Omega(s, w) = sum_a pi(a|s, w) sigma(s, w, a)``, ``sigma_V(s) = sum_w mu(w|s) sigma_Omega(s, w)`` and
  ``gamma_bar = (gamma * lambda)^2``. ``delta_t`` is, by default (``variance_td="critic"``), the critic's own
  TD error ``r + gamma U(s', w) - Q_U(s, w, a)``: the fixed point is then the variance the environment (reward
  noise, slips, option terminations' expectation) adds, not the agent's own random choice of the next option and
  action. ``variance_td="sampled"`` uses ``r + gamma Q_U(s', w', a') - Q_U(s, w, a)`` with the option and action
  actually taken next; its fixed point is the full variance of the return given ``(s, w, a)`` (Sherstan et al.
  2018, lambda = 1). Both fixed points are checked against linear solves in the tests. The default was chosen
  because the sampled error also charges, early in learning, the gap between tried and untried actions' values
  as "variance", and with psi > 0 the agent then learns to avoid the well-explored states near the goal.
- Initial bias (``critic_bias``). All tables start at zero while the goal pays 50, so with constant steps the first
  visits of a pair next to the goal have ``delta`` of about 50 that is the critics' own initial zero, not variance:
  after one visit ``sigma = lr_sigma * 50^2 = 125`` and ``Q_U = lr_critic * 50 = 12.5``. With ``psi > 0`` the
  intra-option step of that first visit is ``-psi (sigma - sigma_Omega) < 0`` (``Q_U - Q_Omega`` is 0 then), so the
  action that reached the goal is dropped and never re-estimated. Measured (``benchmarks/safe_oc_diagnosis.py``,
  ``critic_bias="keep"``, the former temperature 0.1): at the end of 2000 episodes, in 55% of the (trial, option) pairs the goal action of the
  cell below the goal has ``Q_U`` exactly 12.5: one visit, never repeated (52% above; 18-20% with psi = 0), the options there dither (exact
  ``Var[G]`` 47 against 0.8 for the options learned with the default) and the policy-weighted learned ``sigma`` is
  68, its largest entry 210. The default, ``unbiased-steps``, steps every critic entry by ``lr / o_n`` with
  ``o_n = 1 - (1 - lr)^n`` after ``n`` updates (Sutton and Barto's unbiased constant-step trick,
  :func:`unbiased_step`): each entry is the recency-weighted average of its own targets, with weights
  ``lr (1 - lr)^(n - k) / o_n``, and no weight on its initial value; the variance critic takes no sample on a
  pair's first visit (``Q_U(s, w, a)`` holds no target yet, so that ``delta`` is the initial value). The fixed
  points are those of constant steps (``o_n -> 1``), for any map and any initial tables; only the transient goes.
  The alternatives fail by measurement (``safevar reproduce oc``, at the former temperature 0.1): ``keep`` leaves
  the hot spot (8 times psi = 0's test visits below the goal, discounted return 37.9 against 41.0);
  ``correct-variance`` (constant steps, the variance critic's TD error from ``Q / o_n``) keeps psi = 0 bit for bit
  but still lets the safe options linger at the left doorway (6.6 times) and visit the frozen cells more (0.127);
  ``unbiased-values`` (unbiased steps for ``Q_U`` and ``Q_Omega`` only, ``sigma`` keeps its constant step from zero)
  has no hot spot next to the goal either (largest ratio 1.69) but learns the frozen cells' variance later and visits
  them more (0.127). At temperature 1, ``keep`` still visits the frozen cells more (0.132 against 0.069, std of the
  discounted return 11.40 against 8.14) and lingers down the left wall (2.24 times psi = 0's visits per entering
  episode at (2, 1)). Not measured, by the argument above: a warm-up or ``1/n`` steps for
  ``sigma`` alone leave ``Q_U``'s own bias in ``delta`` (and ``1/n`` keeps the first large samples' weight for good,
  where constant steps forget them).
- ``V(s) = sum_w mu(w|s) Q_Omega(s, w)`` with the learned policy over options (``softmax-kappa``, the paper's eq. 7),
  and ``V(s) = max_w Q_Omega(s, w)`` with the original Option-Critic's ``softmax-q`` / ``egreedy-q`` (as its code).

Actor speed (``temperature``). The intra-option step is taken in the logits ``theta / temperature`` (below), so one
unit of advantage moves a logit by ``lr_intra / temperature``. The goal pays 50 and advantages of a few units are
common, so at the former default 0.1 (a logit step of 1.0 per unit) an update or two make an option nearly
deterministic, and an action it stops taking keeps the ``Q_U`` of the last time it was taken. That trapped safe
trials in the top-left corner, the farthest cell from the goal (measured, ``temperature=0.1``, psi 0.01, 30 trials,
seed 0: 4 trapped trials, 1 at psi 0; 16 and 2 of 100): in the top-left room the options were on average 65% greedy
after 50 episodes, while ``Q_Omega`` there was below 1, and 90% at episode 1000 (``Q_Omega`` 4.0 in the trapped
trials, 9.6 in the others). At the end every option of the trapped trials pushed into the corner's walls
(``pi > 0.99``), with ``Q_U`` 5.75 for that action and 0.53 for the others, left from when values there were near
zero. It is not ``sigma = 0`` on unvisited pairs making them look safe: every pair of the corner had over 100
updates. Nor could the terminations (``beta`` 0.74 there) or the policy over options lead out, since all four
options did the same. psi > 0 makes it more common because, before the values arrive, the only signal in the far
room is ``-psi (sigma - sigma_Omega)``, which favours pushing into walls (small ``delta^2``) and saturates the
policies there. Temperature 1 (a logit step of 0.1 per unit, the same order as the policy over options'
``lr_kappa / option_temperature`` = 0.05; the authors' later Safe AC, VPAC, also uses temperature 1) keeps the
actor slower than the critics, the two-timescale condition of actor-critic convergence, so the options still try the
other actions when the values arrive. psi = 0 gains too (29.0 steps an episode at 0.1, 22.2 at 1; discounted return
40.83 and 42.59). Nothing in this depends on the map. Measured (30 trials; temperatures 0.05 to 4 with seed 0, and
0.1, 1, 2 and 3 with seed 1): no trapped trial from 0.5 up; at 2 the safe options linger next to the frozen cells
(1.79 times psi = 0's visits per entering episode at (5, 5), seed 0, 100 trials), and at 3 and 4 they visit the
frozen cells more (0.101 at 3 with seed 1, 0.095 at 4). Lingering is measured with :func:`cell_visits`: the
expected visits of an episode that enters a cell. The plain ratio of visits also counts
the detour, i.e. the episodes that the safe options send along the safe way.

Actors (in this order, after the critics):

- Intra-option (eq. 5): ``theta[s, w, b] += lr_intra * c * (1[b = a] - pi(b|s, w))`` with
  ``c = Q_U(s, w, a) - psi_w sigma(s, w, a)``, minus the baseline ``Q_Omega(s, w) - psi_w sigma_Omega(s, w)`` when
  ``baseline`` is on (it does not change the expected gradient and removes most of its noise). As in Safe AC and in
  the authors' code, the step is the gradient with respect to the logits ``theta / temperature``: it carries no
  ``1 / temperature`` factor.
- Termination (eq. 6), at ``(s', w)`` for the option that was running when ``s'`` was entered:
  ``nu[s', w] -= lr_term * beta (1 - beta) * (A_Q(s', w) - psi_w A_sigma(s', w) + deliberation_cost)`` with
  ``A_Q = Q_Omega(s', w) - V(s')`` and ``A_sigma = sigma_Omega(s', w) - sigma_V(s')``. The deliberation cost
  (Harb et al. 2018) enters the termination gradient only; the critics are not charged for it.
- Policy over options (eq. 7, ``softmax-kappa`` only), ``mu = softmax(kappa[s] / option_temperature)``:
  ``kappa[s', b] += lr_kappa * beta(s', w) * mu(b|s') * (X_b - sum_w' mu(w'|s') X_w')`` with
  ``X_w' = Q_Omega(s', w') - psi_w' sigma_Omega(s', w')``: the all-options form of eq. 7, again in logits.

``psi`` is a number or one value per option (the paper's future work): ``psi_w`` weighs ``sigma`` in every update
that concerns option ``w``.

Per step (Bacon et al.'s order): sample ``s', r``; unless ``s'`` is terminal, terminate ``w`` with probability
``beta(s', w)`` and then draw ``w' ~ mu(.|s')`` (``w' = w`` otherwise), draw ``a' ~ pi(.|s', w')``; update the
critics; then the intra-option, termination and option-policy gradients. Every target, advantage and TD error of a
step is computed from the tables as they were before that step's updates, except that the intra-option actor uses
the freshly updated ``Q_U(s, w, a)``, ``sigma(s, w, a)`` and ``Q_Omega(s, w)`` (as Safe AC). Entering a terminal
state ends the bootstrap; the time limit (``max_steps``) truncates: its last target still bootstraps from ``s'``.

Defaults: the Option-Critic tabular four-rooms settings where they work here (4 options, gamma 0.99, lr_term 0.25,
all tables start at zero, 100 trials), the unbiased critic steps above, and these changes, chosen by small sweeps
(40 trials each) so that psi = 0 learns the task and the paper's effect shows in a run of seconds: lr_critic 0.25
instead of 0.5, lr_intra 0.1 instead of 0.25 and temperature 1 instead of 0.01 (with the frozen cells' N(0, 8^2)
rewards, lr 0.5 and temperature 0.01 make the greedy intra-option policies chase reward noise; 1 rather than the
earlier 0.1, see "Actor speed" above), lr_sigma 0.05 (chosen with constant steps: 0.1 avoided the frozen cells
more but made the safe options dither next to the goal), lr_kappa 0.05 and option_temperature 1 for the policy over
options, 2000 episodes (at 500, psi = 0 still took ~65 steps an episode at temperature 0.1; at 2000, 29-31; at
temperature 1, 21-22), the intra-option baseline on, and psi = 0.01 as the safe setting (psi = 0.1 scales the penalty
past the goal's value: measured here, the agent then rarely reaches the goal).

Each trial has its own random stream (:mod:`safevar.tabular.sampling`); all trials run as parallel threads of one
compiled kernel and the same config and seed give the same arrays bit for bit. With ``std_budget`` set, psi is each trial's
own Lagrange multiplier, moved once per episode toward the spread the budget allows (:mod:`safevar.tabular.budget`);
with one budget per option, each ``psi_w`` is moved by the running std of the returns that follow option ``w``'s
initiations (re-picks included) against its own ``B_w``, and only in episodes where ``w`` was initiated;
without a budget every number is what it was before the budget existed. :func:`train_reference` is the same
algorithm in plain Python; the tests hold the kernel to it step for step.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from safevar.config import arg, check, psi_text
from safevar.envs.model import TabularModel, make_model
from safevar.finite import run_episodes_checked
from safevar.tabular import budget
from safevar.tabular.rollouts import Rollouts, sample_option_rollouts
from safevar.tabular.sampling import (
    sample_probs,
    sample_start,
    sample_step,
    softmax_row,
    trial_seeds,
    uniform,
)

DEFAULT_ENV = "safevar/FourRooms-v0"
POLICIES_OVER_OPTIONS = ("softmax-kappa", "softmax-q", "egreedy-q")
VARIANCE_TDS = ("critic", "sampled")
CRITIC_BIASES = ("keep", "correct-variance", "unbiased-steps", "unbiased-values")


@dataclass(frozen=True)
class Config:
    psi: float | tuple[float, ...] = arg(
        0.0,
        "variance penalty psi >= 0: one number, or one value per option (0 is the risk-neutral Option-Critic)",
    )
    std_budget: float | tuple[float, ...] | None = arg(
        None,
        "std budget B on the discounted return from the start distribution (the units of the exact evaluator's G "
        "and summary.json's): psi becomes each trial's own multiplier (every option's psi_w moves by the same "
        "step), moved once per episode by projected dual ascent until the running std of the trial's discounted "
        "returns meets B (safevar.tabular.budget); or one budget per option joined by commas (8,8,20,20): option w "
        "gets its own multiplier psi_w, moved by the running std of the returns that follow its initiations "
        "against B_w (0: no budget for that option); unset or 0: a fixed psi",
    )
    lr_psi: float = arg(
        0.00002, "std_budget only: the multiplier's step per episode, psi_w += lr_psi (std_hat / B - 1)"
    )
    psi_max: float = arg(0.05, "std_budget only: each psi_w is kept in [0, psi_max]")
    spread_rate: float = arg(
        0.01,
        "step of the running mean and second moment of each trial's discounted episode returns, whose variance is "
        "Var_hat (a window of about 1 / spread_rate episodes)",
    )
    options: int = arg(4, "number of options")
    gamma: float = arg(0.99, "discount factor in [0, 1]")
    lam: float = arg(
        1.0, "lambda in gamma_bar = (gamma * lambda)^2, the variance critic's discount (1: Var[G])"
    )
    lr_critic: float = arg(
        0.25, "step size of Q_Omega and Q_U (Option-Critic: 0.5; noisy frozen rewards want less)"
    )
    lr_sigma: float = arg(0.05, "step size of the variance critic sigma")
    lr_intra: float = arg(0.1, "step size of the intra-option policies (Option-Critic: 0.25); 0 freezes them")
    lr_term: float = arg(0.25, "step size of the terminations (Option-Critic: 0.25); 0 freezes them")
    lr_kappa: float = arg(
        0.05, "step size of the policy over options kappa (softmax-kappa only); 0 freezes it"
    )
    temperature: float = arg(
        1.0,
        "softmax temperature of the intra-option policies (> 0; Option-Critic: 0.01): the actor's logit step is "
        "lr_intra / temperature per unit of advantage",
    )
    policy_over_options: str = arg(
        "softmax-kappa",
        "softmax-kappa (own parameters, eq. 7), or the original Option-Critic's softmax-q / egreedy-q on Q_Omega",
    )
    option_temperature: float = arg(1.0, "temperature of softmax-kappa and softmax-q (> 0)")
    epsilon: float = arg(0.01, "exploration of egreedy-q, in [0, 1]")
    variance_td: str = arg(
        "critic",
        "TD error in the variance target: critic (r + gamma U - Q_U) or sampled (r + gamma Q_U(s', w', a') - Q_U)",
    )
    critic_bias: str = arg(
        "unbiased-steps",
        "how the critics treat their initial zeros: unbiased-steps (each entry steps lr / o_n, o_n = 1 - (1 - lr)^n: "
        "it averages its own targets only; no variance sample before Q_U(s, w, a) has a target), correct-variance "
        "(constant steps; only the variance critic's TD error uses Q / o_n), unbiased-values (Q_U and Q_Omega only), "
        "keep (constant steps: the original Option-Critic)",
    )
    baseline: bool = arg(
        True, "subtract Q_Omega(s, w) - psi_w sigma_Omega(s, w) in the intra-option gradient"
    )
    deliberation_cost: float = arg(0.0, "deliberation cost xi >= 0 added to the termination advantage")
    nu_init: float = arg(0.0, "initial termination logit (0: beta = 0.5 everywhere)")
    trials: int = arg(100, "independent trials, run together in one compiled batch")
    episodes: int = arg(2000, "episodes per trial")
    max_steps: int = arg(500, "time limit: an episode is truncated (not terminated) after this many steps")
    seed: int = arg(0, "seed of every random draw; each trial gets its own stream from it")

    def __post_init__(self) -> None:
        # "8,8,20,20" from the command line, a list from TOML or JSON: a number or a tuple, as psi
        object.__setattr__(self, "std_budget", budget.parse_budget(self.std_budget))
        check(self.options >= 1, f"options must be >= 1, got {self.options}")
        psi = self.psi if isinstance(self.psi, tuple) else (self.psi,)
        check(len(psi) > 0, "psi needs at least one value")
        check(
            len(psi) in (1, self.options),
            f"psi must be one number or one value per option ({self.options}), got {len(psi)} values",
        )
        check(all(np.isfinite(p) for p in psi), f"psi must be finite, got {self.psi}")
        check(all(p >= 0 for p in psi), f"psi must be >= 0, got {self.psi}")
        check(0.0 <= self.gamma <= 1.0, f"gamma must be in [0, 1], got {self.gamma}")
        check(0.0 <= self.lam <= 1.0, f"lam (lambda) must be in [0, 1], got {self.lam}")
        for name in ("lr_critic", "lr_sigma", "lr_intra", "lr_term", "lr_kappa"):
            check(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        check(self.temperature > 0, f"temperature must be > 0, got {self.temperature}")
        check(
            self.policy_over_options in POLICIES_OVER_OPTIONS,
            f"policy_over_options must be one of {', '.join(POLICIES_OVER_OPTIONS)}, got {self.policy_over_options!r}",
        )
        check(
            self.variance_td in VARIANCE_TDS,
            f"variance_td must be one of {', '.join(VARIANCE_TDS)}, got {self.variance_td!r}",
        )
        check(
            self.critic_bias in CRITIC_BIASES,
            f"critic_bias must be one of {', '.join(CRITIC_BIASES)}, got {self.critic_bias!r}",
        )
        check(self.option_temperature > 0, f"option_temperature must be > 0, got {self.option_temperature}")
        check(0.0 <= self.epsilon <= 1.0, f"epsilon must be in [0, 1], got {self.epsilon}")
        check(self.deliberation_cost >= 0, f"deliberation_cost must be >= 0, got {self.deliberation_cost}")
        check(np.isfinite(self.nu_init), f"nu_init must be finite, got {self.nu_init}")
        check(self.trials >= 1, f"trials must be >= 1, got {self.trials}")
        check(self.episodes >= 1, f"episodes must be >= 1, got {self.episodes}")
        check(self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")
        check(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        budget.check_config(self)

    @property
    def gamma_bar(self) -> float:
        return (self.gamma * self.lam) ** 2

    @property
    def psi_per_option(self) -> NDArray[np.float64]:
        """``psi_w`` for every option ``[W]``."""
        psi = np.asarray(self.psi if isinstance(self.psi, tuple) else (self.psi,), dtype=float)
        return np.broadcast_to(psi, (self.options,)).copy()

    @property
    def mode(self) -> int:
        return POLICIES_OVER_OPTIONS.index(self.policy_over_options)


@dataclass(frozen=True, eq=False)
class Result:
    """What :func:`train` returns; every array has a leading trials axis."""

    theta: NDArray[np.float64]  # [trials, S, W, A] intra-option preferences
    nu: NDArray[np.float64]  # [trials, S, W] termination logits
    kappa: NDArray[
        np.float64
    ]  # [trials, S, W] policy-over-options preferences (softmax-kappa; zero otherwise)
    q_u: NDArray[np.float64]  # [trials, S, W, A]
    q_omega: NDArray[np.float64]  # [trials, S, W]
    sigma: NDArray[np.float64]  # [trials, S, W, A] variance of the return given (s, w, a)
    # [trials, S, W, A] / [S, W] / [S, W, A]: o_n = 1 - (1 - lr)^n, the total weight of the n targets in each critic
    # entry (the rest, (1 - lr)^n, is the initial zero's)
    q_u_weight: NDArray[np.float64]
    q_omega_weight: NDArray[np.float64]
    sigma_weight: NDArray[np.float64]
    intra_policy: NDArray[np.float64]  # [trials, S, W, A] pi(a|s, w)
    termination: NDArray[np.float64]  # [trials, S, W] beta(s, w)
    option_policy: NDArray[np.float64]  # [trials, S, W] mu(w|s)
    returns: NDArray[np.float64]  # [trials, episodes], undiscounted
    discounted_returns: NDArray[np.float64]  # [trials, episodes], sum of gamma^t r
    abs_td_errors: NDArray[np.float64]  # [trials, episodes]: sum over the episode of |r + gamma U - Q_U|
    option_switches: NDArray[np.int64]  # [trials, episodes]: steps where the active option changed
    episode_lengths: NDArray[np.int64]  # [trials, episodes]
    frozen_steps: NDArray[np.int64]  # [trials, episodes]: steps that started in a frozen cell
    steps: NDArray[np.int64]  # [trials]: transitions per trial
    # [trials, episodes]: psi after each episode's multiplier step, averaged over the options (constant without
    # std_budget), and the running std of the discounted returns up to that episode (safevar.tabular.budget)
    psi_trace: NDArray[np.float64]
    return_std_trace: NDArray[np.float64]
    # [trials, episodes, W] with per-option budgets ([trials, 1, W], the last episode's, otherwise): each psi_w after
    # each episode's multiplier steps, and the running std of the returns that follow option w's initiations (NaN
    # before w's first initiation)
    option_psi_trace: NDArray[np.float64]
    option_std_trace: NDArray[np.float64]
    psi_final: NDArray[np.float64]  # [trials, W]: each trial's psi_w at the end
    config: Config
    seed: int
    seconds: float
    model: TabularModel


# ---------------------------------------------------------------------------------------------------------------
# Policies from parameters (compiled, so that the kernel and the reference compute them bit for bit alike)


@njit(cache=True)
def sigmoid(x):
    if x >= 0.0:
        return 1.0 / (1.0 + np.exp(-x))
    e = np.exp(x)
    return e / (1.0 + e)


@njit(cache=True)
def option_row(mode, kappa_s, q_omega_s, option_temperature, epsilon, out):
    """``mu(.|s)`` into ``out``: softmax of kappa (mode 0) or of Q_Omega (mode 1), or epsilon-greedy on Q_Omega."""
    W = out.shape[0]
    if mode == 0:
        softmax_row(kappa_s, option_temperature, out)
    elif mode == 1:
        softmax_row(q_omega_s, option_temperature, out)
    else:
        best = 0
        for w in range(1, W):
            if q_omega_s[w] > q_omega_s[best]:
                best = w
        for w in range(W):
            out[w] = epsilon / W
        out[best] += 1.0 - epsilon


@njit(cache=True)
def state_value(mode, mu_s, q_omega_s):
    """``V(s)``: the expectation under mu for softmax-kappa, the maximum for the original Option-Critic's modes."""
    if mode == 0:
        v = 0.0
        for w in range(q_omega_s.shape[0]):
            v += mu_s[w] * q_omega_s[w]
        return v
    v = q_omega_s[0]
    for w in range(1, q_omega_s.shape[0]):
        if q_omega_s[w] > v:
            v = q_omega_s[w]
    return v


@njit(cache=True)
def debiased(x, weight):
    """``x / o_n``: an average of targets that started at zero, with the initial zero's weight removed (as Adam's
    bias correction); ``x`` itself while it holds no target (``o_n = 0``)."""
    return x / weight if weight > 0.0 else x


@njit(cache=True)
def unbiased_step(lr, weight):
    """Sutton and Barto's unbiased constant step (exercise 2.7): ``(lr / o_n, o_n)``, ``o_n = o + lr (1 - o)``.

    ``x += (lr / o_n) (y - x)`` makes ``x`` the average of its targets with weights ``lr (1 - lr)^(n - k)``,
    normalised by ``o_n = 1 - (1 - lr)^n``, and no weight on its initial value; the first step is 1 and the step tends
    to ``lr``. ``weight = o_{n-1}`` starts at 0. With ``lr = 0`` it returns ``(0, 0)``.
    """
    new = weight + lr * (1.0 - weight)
    step = lr / new if new > 0.0 else 0.0
    return step, new


@njit(cache=True)
def weighted_sum(p, x):
    total = 0.0
    for i in range(p.shape[0]):
        total += p[i] * x[i]
    return total


def policies(config: Config, theta: NDArray, nu: NDArray, kappa: NDArray, q_omega: NDArray):
    """``pi [.., S, W, A]``, ``beta [.., S, W]``, ``mu [.., S, W]`` of the given tables (any leading axes)."""
    z = (theta - theta.max(axis=-1, keepdims=True)) / config.temperature
    pi = np.exp(z)
    pi /= pi.sum(axis=-1, keepdims=True)
    beta = 1.0 / (1.0 + np.exp(-nu))
    if config.policy_over_options == "egreedy-q":
        best = np.argmax(q_omega, axis=-1)
        mu = np.full(q_omega.shape, config.epsilon / config.options)
        np.put_along_axis(mu, best[..., None], mu.take(0, axis=-1)[..., None] + 1.0 - config.epsilon, axis=-1)
    else:
        prefs = kappa if config.policy_over_options == "softmax-kappa" else q_omega
        z = (prefs - prefs.max(axis=-1, keepdims=True)) / config.option_temperature
        mu = np.exp(z)
        mu /= mu.sum(axis=-1, keepdims=True)
    return pi, beta, mu


# ---------------------------------------------------------------------------------------------------------------
# Training


def _check_model(model: TabularModel) -> None:
    if model.n_actions < 2:
        raise ValueError("the environment needs at least two actions")


def _tables(config: Config, model: TabularModel):
    T, S, W, A = config.trials, model.n_states, config.options, model.n_actions
    return {
        "theta": np.zeros((T, S, W, A)),
        "nu": np.full((T, S, W), float(config.nu_init)),
        "kappa": np.zeros((T, S, W)),
        "q_u": np.zeros((T, S, W, A)),
        "q_omega": np.zeros((T, S, W)),
        "sigma": np.zeros((T, S, W, A)),
        "q_u_weight": np.zeros((T, S, W, A)),
        "q_omega_weight": np.zeros((T, S, W)),
        "sigma_weight": np.zeros((T, S, W, A)),
    }


def _outputs(config: Config):
    shape = (config.trials, config.episodes)
    option_episodes = config.episodes if budget.per_option(config) else 1
    return {
        "returns": np.zeros(shape),
        "discounted_returns": np.zeros(shape),
        "abs_td_errors": np.zeros(shape),
        "option_switches": np.zeros(shape, np.int64),
        "episode_lengths": np.zeros(shape, np.int64),
        "frozen_steps": np.zeros(shape, np.int64),
        "psi_trace": np.zeros(shape),
        "return_std_trace": np.zeros(shape),
        # every episode with per-option budgets; otherwise only the last episode's (one slot, rewritten)
        "option_psi_trace": np.zeros((config.trials, option_episodes, config.options)),
        "option_std_trace": np.zeros((config.trials, option_episodes, config.options)),
    }


def _multipliers(config: Config) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Each trial's psi_w ``[trials, W]`` (its multipliers with a budget), its running return moments ``[trials,
    3]`` and those of the returns after each option's initiations ``[trials, W, 3]``."""
    psi = np.tile(config.psi_per_option, (config.trials, 1))
    moments = np.zeros((config.trials, budget.MOMENTS))
    return psi, moments, np.zeros((config.trials, config.options, budget.MOMENTS))


def _result(config, model, tables, outs, steps, seconds, psi) -> Result:
    pi, beta, mu = policies(config, tables["theta"], tables["nu"], tables["kappa"], tables["q_omega"])
    return Result(
        **tables, **outs, intra_policy=pi, termination=beta, option_policy=mu, steps=steps, psi_final=psi,
        config=config, seed=config.seed, seconds=seconds, model=model,
    )  # fmt: skip


def _scalars(config: Config) -> tuple:
    return (
        config.mode, float(config.gamma), float(config.gamma_bar), float(config.lr_critic), float(config.lr_sigma),
        float(config.lr_intra), float(config.lr_term), float(config.lr_kappa), float(config.temperature),
        float(config.option_temperature), float(config.epsilon), config.variance_td == "sampled",
        CRITIC_BIASES.index(config.critic_bias), bool(config.baseline), float(config.deliberation_cost),
        budget.kernel_budget(config), float(config.lr_psi), float(config.psi_max), float(config.spread_rate),
        budget.option_budgets(config, config.options),
    )  # fmt: skip


def train(
    config: Config,
    env: str | TabularModel = DEFAULT_ENV,
    *,
    progress: bool = False,
    chunk_episodes: int = 50,
    on_chunk: Callable[[int, Result], None] | None = None,
    **env_kwargs,
) -> Result:
    """Run ``config.trials`` trials of Safe Option-Critic together; ``env`` is a Gymnasium id or a model.

    The episodes run in chunks (for the progress bar); chunking does not change any number. ``on_chunk``, if given,
    is called after each chunk with the number of episodes done and a snapshot :class:`Result` (copies of the
    tables; the curves are filled up to that episode), e.g. to follow the critics over training.
    """
    from tqdm.auto import tqdm

    model = make_model(env, **env_kwargs)
    _check_model(model)
    sp = model.sparse()
    tables = _tables(config, model)
    outs = _outputs(config)
    steps = np.zeros(config.trials, np.int64)
    rng = trial_seeds(config.seed, config.trials)
    psi, moments, option_moments = _multipliers(config)
    started = time.perf_counter()
    bar = tqdm(
        total=config.episodes,
        desc=f"safe-oc psi={psi_text(config.psi)}",
        unit="ep",
        disable=None if progress else True,  # on a terminal only
    )

    def run(first: int, count: int) -> None:
        _train_kernel(
            sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std, sp.terminal, sp.start_cum, sp.frozen,
            *tables.values(), rng, first, count, config.max_steps, psi, moments, option_moments, *_scalars(config),
            *outs.values(), steps,
        )  # fmt: skip

    for first in range(0, config.episodes, chunk_episodes):
        count = min(chunk_episodes, config.episodes - first)
        run_episodes_checked(run, first, count, [*tables.values(), rng, steps, psi, moments, option_moments], tables,
                             f"safe-oc psi={psi_text(config.psi)}")  # fmt: skip
        bar.update(count)
        if on_chunk is not None:
            snapshot = {name: table.copy() for name, table in tables.items()}
            curves = {name: curve.copy() for name, curve in outs.items()}
            seconds = time.perf_counter() - started
            snapshot_result = _result(config, model, snapshot, curves, steps.copy(), seconds, psi.copy())
            on_chunk(first + count, snapshot_result)
    bar.close()
    return _result(config, model, tables, outs, steps, time.perf_counter() - started, psi)


@njit(cache=True)
def _run_trial(
    t, next_state, cum_prob, r_mean, r_std, terminal, start_cum, frozen,
    theta, nu, kappa, q_u, q_omega, sigma, q_u_weight, q_omega_weight, sigma_weight, rng, first, count, max_steps,
    psi, moments, option_moments, mode, gamma, gamma_bar, lr_c, lr_s, lr_intra, lr_term, lr_kappa, temperature,
    option_temperature, epsilon, sampled_td, critic_bias, baseline, xi, std_budget, lr_psi, psi_max, spread_rate,
    option_budgets, returns, discounted, abs_td, switches, lengths, frozen_steps, psi_trace, std_trace,
    option_psi_trace, option_std_trace, steps,
):  # fmt: skip
    S, W, A = q_u.shape
    # Caches of pi, beta and mu, recomputed row by row whenever their parameters change.
    pi = np.empty((S, W, A))
    beta = np.empty((S, W))
    mu = np.empty((S, W))
    for s in range(S):
        for w in range(W):
            softmax_row(theta[s, w], temperature, pi[s, w])
            beta[s, w] = sigmoid(nu[s, w])
        option_row(mode, kappa[s], q_omega[s], option_temperature, epsilon, mu[s])
    sigma_omega2 = np.empty(W)
    q_hat2 = np.empty(W)
    # The episode's rewards, the option initiated at each step (-1: none) and the returns that follow each step.
    rewards = np.empty(max_steps)
    initiated = np.empty(max_steps + 1, np.int64)
    following = np.empty(max_steps)
    for ep in range(first, first + count):
        s = sample_start(rng, t, start_cum)
        w = sample_probs(rng, t, mu[s])
        a = sample_probs(rng, t, pi[s, w])
        initiated[0] = w
        ret, disc_ret, discount, td_sum, n_switch, n_frozen, k = 0.0, 0.0, 1.0, 0.0, 0, 0, 0
        while k < max_steps:
            s2, r = sample_step(rng, t, s, a, next_state, cum_prob, r_mean, r_std)
            rewards[k] = r
            initiated[k + 1] = -1
            k += 1
            if frozen[s]:
                n_frozen += 1
            ret += r
            disc_ret += discount * r
            discount *= gamma
            done = terminal[s2]
            w2, a2 = w, 0
            b2, v2, sigma_v2, u, u_sigma, q_next = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
            if not done:
                b2 = beta[s2, w]
                if uniform(rng, t) < b2:
                    w2 = sample_probs(rng, t, mu[s2])
                    initiated[k] = w2  # an initiation at step k, a re-pick of w included
                if w2 != w:
                    n_switch += 1
                a2 = sample_probs(rng, t, pi[s2, w2])
                v2 = state_value(mode, mu[s2], q_omega[s2])
                for o in range(W):
                    sigma_omega2[o] = weighted_sum(pi[s2, o], sigma[s2, o])
                sigma_v2 = weighted_sum(mu[s2], sigma_omega2)
                u = (1.0 - b2) * q_omega[s2, w] + b2 * v2
                u_sigma = (1.0 - b2) * sigma_omega2[w] + b2 * sigma_v2
                q_next = q_u[s2, w2, a2]
            # Critics.
            target = r + gamma * u
            delta_omega = target - q_omega[s, w]
            delta_u = target - q_u[s, w, a]
            delta = r + gamma * q_next - q_u[s, w, a] if sampled_td else delta_u
            informed = True
            if critic_bias == 1:  # the variance critic's TD error from the bias-corrected critics
                informed = q_u_weight[s, w, a] > 0.0 or lr_c == 0.0  # Q_U(s, w, a) holds a target already
                q_hat = debiased(q_u[s, w, a], q_u_weight[s, w, a])
                if sampled_td:
                    delta = r + gamma * debiased(q_next, q_u_weight[s2, w2, a2]) - q_hat
                else:
                    u_hat = 0.0
                    if not done:
                        for o in range(W):
                            q_hat2[o] = debiased(q_omega[s2, o], q_omega_weight[s2, o])
                        u_hat = (1.0 - b2) * q_hat2[w] + b2 * state_value(mode, mu[s2], q_hat2)
                    delta = r + gamma * u_hat - q_hat
            delta_sigma = delta * delta + gamma_bar * u_sigma - sigma[s, w, a]
            td_sum += abs(delta_u)
            step_omega, step_u, step_sigma = lr_c, lr_c, (lr_s if informed else 0.0)
            if (
                critic_bias >= 2
            ):  # the value critics step lr / o_n; no variance sample before Q_U has a target
                informed = q_u_weight[s, w, a] > 0.0 or lr_c == 0.0
                step_omega, q_omega_weight[s, w] = unbiased_step(lr_c, q_omega_weight[s, w])
                step_u, q_u_weight[s, w, a] = unbiased_step(lr_c, q_u_weight[s, w, a])
                step_sigma = 0.0
                if informed and critic_bias == 3:  # unbiased-values: sigma keeps its constant step
                    step_sigma = lr_s
                elif informed:  # unbiased-steps: sigma too
                    step_sigma, sigma_weight[s, w, a] = unbiased_step(lr_s, sigma_weight[s, w, a])
            elif critic_bias == 1:
                q_omega_weight[s, w] += lr_c * (1.0 - q_omega_weight[s, w])
                q_u_weight[s, w, a] += lr_c * (1.0 - q_u_weight[s, w, a])
            q_omega[s, w] += step_omega * delta_omega
            q_u[s, w, a] += step_u * delta_u
            sigma[s, w, a] += step_sigma * delta_sigma
            if mode != 0:
                option_row(mode, kappa[s], q_omega[s], option_temperature, epsilon, mu[s])
            # Intra-option policy (eq. 5).
            psi_w = psi[w]
            if lr_intra > 0.0:
                critic = q_u[s, w, a] - psi_w * sigma[s, w, a]
                if baseline:
                    critic -= q_omega[s, w] - psi_w * weighted_sum(pi[s, w], sigma[s, w])
                step = lr_intra * critic
                for b in range(A):
                    indicator = 1.0 if b == a else 0.0
                    theta[s, w, b] += step * (indicator - pi[s, w, b])
                softmax_row(theta[s, w], temperature, pi[s, w])
            if not done:
                # Termination (eq. 6) of the option that entered s'.
                if lr_term > 0.0:
                    advantage = (q_omega[s2, w] - v2) - psi_w * (sigma_omega2[w] - sigma_v2) + xi
                    nu[s2, w] -= lr_term * b2 * (1.0 - b2) * advantage
                    beta[s2, w] = sigmoid(nu[s2, w])
                # Policy over options (eq. 7).
                if mode == 0 and lr_kappa > 0.0:
                    mean = 0.0
                    for o in range(W):
                        mean += mu[s2, o] * (q_omega[s2, o] - psi[o] * sigma_omega2[o])
                    for o in range(W):
                        x = q_omega[s2, o] - psi[o] * sigma_omega2[o]
                        kappa[s2, o] += lr_kappa * b2 * mu[s2, o] * (x - mean)
                    option_row(mode, kappa[s2], q_omega[s2], option_temperature, epsilon, mu[s2])
            s, w, a = s2, w2, a2
            if done:
                break
        returns[t, ep] = ret
        discounted[t, ep] = disc_ret
        abs_td[t, ep] = td_sum
        switches[t, ep] = n_switch
        lengths[t, ep] = k
        frozen_steps[t, ep] = n_frozen
        steps[t] += k
        # The multipliers: one projected dual-ascent step per episode, every option's by the same error.
        std_hat = budget.running_std(moments, disc_ret, spread_rate)
        for o in range(W):
            psi[o] = budget.dual_step(psi[o], std_hat, std_budget, lr_psi, psi_max)
        # Per-option budgets: the returns after each initiation into its option's moments, then psi_w's own step
        # (no-ops for psi without per-option budgets: B_w = 0; the estimates are kept all the same).
        budget.initiation_returns(rewards, k, gamma, following)
        budget.option_budget_step(
            option_moments, psi, initiated, following, k, spread_rate, option_budgets, lr_psi, psi_max
        )
        psi_sum = 0.0
        slot = min(
            ep, option_psi_trace.shape[1] - 1
        )  # one slot per episode, or one for all (no per-option budget)
        for o in range(W):
            psi_sum += psi[o]
            option_psi_trace[t, slot, o] = psi[o]
            option_std_trace[t, slot, o] = budget.moments_std(option_moments[o])
        psi_trace[t, ep] = psi_sum / W
        std_trace[t, ep] = std_hat


@njit(parallel=True, cache=True)
def _train_kernel(
    next_state, cum_prob, r_mean, r_std, terminal, start_cum, frozen,
    theta, nu, kappa, q_u, q_omega, sigma, q_u_weight, q_omega_weight, sigma_weight, rng, first, count, max_steps,
    psi, moments, option_moments, mode, gamma, gamma_bar, lr_c, lr_s, lr_intra, lr_term, lr_kappa, temperature,
    option_temperature, epsilon, sampled_td, critic_bias, baseline, xi, std_budget, lr_psi, psi_max, spread_rate,
    option_budgets, returns, discounted, abs_td, switches, lengths, frozen_steps, psi_trace, std_trace,
    option_psi_trace, option_std_trace, steps,
):  # fmt: skip
    for t in prange(theta.shape[0]):
        _run_trial(
            t, next_state, cum_prob, r_mean, r_std, terminal, start_cum, frozen,
            theta[t], nu[t], kappa[t], q_u[t], q_omega[t], sigma[t], q_u_weight[t], q_omega_weight[t],
            sigma_weight[t], rng, first, count, max_steps, psi[t], moments[t], option_moments[t], mode, gamma,
            gamma_bar, lr_c, lr_s, lr_intra, lr_term, lr_kappa, temperature, option_temperature, epsilon, sampled_td,
            critic_bias, baseline, xi, std_budget, lr_psi, psi_max, spread_rate, option_budgets,
            returns, discounted, abs_td, switches, lengths, frozen_steps, psi_trace, std_trace, option_psi_trace,
            option_std_trace, steps,
        )  # fmt: skip


def train_reference(config: Config, env: str | TabularModel = DEFAULT_ENV, **env_kwargs) -> Result:
    """The same algorithm as :func:`train`, written plainly: one trial, one step at a time, no caches.

    It draws from the same random streams in the same order, so on the same seed it takes the same actions and
    computes the same tables bit for bit; the tests compare the two. It is slow (pure Python): use it to read or to
    check the algorithm, not to run experiments.
    """
    model = make_model(env, **env_kwargs)
    _check_model(model)
    sp = model.sparse()
    W, A = config.options, model.n_actions
    tables = _tables(config, model)
    outs = _outputs(config)
    steps = np.zeros(config.trials, np.int64)
    rng = trial_seeds(config.seed, config.trials)
    psi_all, moments_all, option_moments_all = _multipliers(config)
    option_budgets = budget.option_budgets(config, W)
    gamma, mode = config.gamma, config.mode
    started = time.perf_counter()
    for t in range(config.trials):
        psi, moments, option_moments = psi_all[t], moments_all[t], option_moments_all[t]
        theta, nu, kappa = tables["theta"][t], tables["nu"][t], tables["kappa"][t]
        q_u, q_omega, sigma = tables["q_u"][t], tables["q_omega"][t], tables["sigma"][t]
        weight_u, weight_omega = tables["q_u_weight"][t], tables["q_omega_weight"][t]
        weight_sigma = tables["sigma_weight"][t]

        def pi(state: int, option: int, theta=theta) -> np.ndarray:
            out = np.empty(A)
            softmax_row(theta[state, option], config.temperature, out)
            return out

        def mu(state: int, kappa=kappa, q_omega=q_omega) -> np.ndarray:
            out = np.empty(W)
            option_row(mode, kappa[state], q_omega[state], config.option_temperature, config.epsilon, out)
            return out

        def sigma_omega(state: int, option: int, sigma=sigma) -> float:  # sum_a pi(a|s, w) sigma(s, w, a)
            return float(weighted_sum(pi(state, option), sigma[state, option]))

        for ep in range(config.episodes):
            s = sample_start(rng, t, sp.start_cum)
            w = sample_probs(rng, t, mu(s))
            a = sample_probs(rng, t, pi(s, w))
            discount = 1.0
            rewards, initiated = [], {0: w}  # step index -> the option initiated at that step
            for k in range(1, config.max_steps + 1):
                s2, r = sample_step(rng, t, s, a, sp.next_state, sp.cum_prob, sp.reward_mean, sp.reward_std)
                rewards.append(r)
                outs["frozen_steps"][t, ep] += int(model.frozen[s])
                outs["returns"][t, ep] += r
                outs["discounted_returns"][t, ep] += discount * r
                discount *= gamma
                done = bool(model.terminal[s2])
                w2, a2 = w, 0
                b2 = v2 = sigma_v2 = u = u_sigma = q_next = 0.0
                sigma_omega2 = np.zeros(W)
                if not done:
                    # The option that entered s' ends with probability beta(s', w); a new one is drawn from mu.
                    b2 = float(sigmoid(nu[s2, w]))
                    mu2 = mu(s2)
                    if uniform(rng, t) < b2:
                        w2 = sample_probs(rng, t, mu2)
                        initiated[k] = w2  # the next step, k, starts with an initiation (re-picking w counts)
                    outs["option_switches"][t, ep] += int(w2 != w)
                    a2 = sample_probs(rng, t, pi(s2, w2))
                    v2 = float(state_value(mode, mu2, q_omega[s2]))
                    sigma_omega2 = np.array([sigma_omega(s2, o) for o in range(W)])
                    sigma_v2 = float(weighted_sum(mu2, sigma_omega2))
                    u = (1.0 - b2) * q_omega[s2, w] + b2 * v2
                    u_sigma = (1.0 - b2) * sigma_omega2[w] + b2 * sigma_v2
                    q_next = q_u[s2, w2, a2]
                # Critics: intra-option Q-learning toward r + gamma U(s', w); the variance critic (eq. 4).
                target = r + gamma * u
                delta_omega = target - q_omega[s, w]
                delta_u = target - q_u[s, w, a]
                delta = r + gamma * q_next - q_u[s, w, a] if config.variance_td == "sampled" else delta_u
                informed = True
                if config.critic_bias == "correct-variance":
                    # The same TD error from the critics with their initial zeros' weight removed.
                    informed = weight_u[s, w, a] > 0 or config.lr_critic == 0
                    q_hat = debiased(q_u[s, w, a], weight_u[s, w, a])
                    if config.variance_td == "sampled":
                        delta = r + gamma * debiased(q_next, weight_u[s2, w2, a2]) - q_hat
                    else:
                        u_hat = 0.0
                        if not done:
                            q_hat2 = np.array(
                                [debiased(q_omega[s2, o], weight_omega[s2, o]) for o in range(W)]
                            )
                            u_hat = (1.0 - b2) * q_hat2[w] + b2 * state_value(mode, mu(s2), q_hat2)
                        delta = r + gamma * u_hat - q_hat
                delta_sigma = delta * delta + config.gamma_bar * u_sigma - sigma[s, w, a]
                outs["abs_td_errors"][t, ep] += abs(delta_u)
                step_omega, step_u = config.lr_critic, config.lr_critic
                step_sigma = config.lr_sigma if informed else 0.0
                if config.critic_bias in ("unbiased-steps", "unbiased-values"):
                    informed = weight_u[s, w, a] > 0 or config.lr_critic == 0
                    step_omega, weight_omega[s, w] = unbiased_step(config.lr_critic, weight_omega[s, w])
                    step_u, weight_u[s, w, a] = unbiased_step(config.lr_critic, weight_u[s, w, a])
                    step_sigma = 0.0
                    if informed and config.critic_bias == "unbiased-values":
                        step_sigma = config.lr_sigma
                    elif informed:
                        step_sigma, weight_sigma[s, w, a] = unbiased_step(
                            config.lr_sigma, weight_sigma[s, w, a]
                        )
                elif config.critic_bias == "correct-variance":
                    weight_omega[s, w] += config.lr_critic * (1.0 - weight_omega[s, w])
                    weight_u[s, w, a] += config.lr_critic * (1.0 - weight_u[s, w, a])
                q_omega[s, w] += step_omega * delta_omega
                q_u[s, w, a] += step_u * delta_u
                sigma[s, w, a] += step_sigma * delta_sigma
                # Intra-option policy (eq. 5): logits step along (Q_U - psi sigma) [- baseline] * grad log pi.
                if config.lr_intra > 0:
                    critic = q_u[s, w, a] - psi[w] * sigma[s, w, a]
                    if config.baseline:
                        critic -= q_omega[s, w] - psi[w] * sigma_omega(s, w)
                    theta[s, w] += config.lr_intra * critic * (np.eye(A)[a] - pi(s, w))
                if not done:
                    # Termination (eq. 6): -grad beta * (A_Q - psi A_sigma + xi).
                    if config.lr_term > 0:
                        advantage = (q_omega[s2, w] - v2) - psi[w] * (sigma_omega2[w] - sigma_v2)
                        advantage += config.deliberation_cost
                        nu[s2, w] -= config.lr_term * b2 * (1.0 - b2) * advantage
                    # Policy over options (eq. 7): beta * sum_w' grad mu(w'|s') (Q_Omega - psi sigma_Omega).
                    if mode == 0 and config.lr_kappa > 0:
                        mu2 = mu(s2)
                        x = q_omega[s2] - psi * sigma_omega2
                        mean = float(weighted_sum(mu2, x))
                        kappa[s2] += config.lr_kappa * b2 * mu2 * (x - mean)
                s, w, a = s2, w2, a2
                outs["episode_lengths"][t, ep] = k
                if done:
                    break
            steps[t] += outs["episode_lengths"][t, ep]
            # The multipliers (projected dual ascent on the running std of the discounted returns), once per episode.
            std_hat = budget.running_std(moments, outs["discounted_returns"][t, ep], config.spread_rate)
            for o in range(W):
                psi[o] = budget.dual_step(
                    psi[o], std_hat, budget.kernel_budget(config), config.lr_psi, config.psi_max
                )
            # Per-option budgets: the return after each initiation, discounted from its step, into its option's
            # moments in step order; then one step of psi_w for each option initiated in the episode.
            length = len(rewards)
            following, later = [0.0] * length, 0.0
            for j in reversed(range(length)):
                later = rewards[j] + gamma * later
                following[j] = later
            for o in range(W):
                samples = [following[j] for j in sorted(initiated) if j < length and initiated[j] == o]
                for sample in samples:
                    budget.running_std(option_moments[o], sample, config.spread_rate)
                if samples:
                    std_o = budget.moments_std(option_moments[o])
                    psi[o] = budget.dual_step(psi[o], std_o, option_budgets[o], config.lr_psi, config.psi_max)
                outs["option_std_trace"][t, min(ep, outs["option_std_trace"].shape[1] - 1), o] = (
                    budget.moments_std(option_moments[o])
                )
            outs["option_psi_trace"][t, min(ep, outs["option_psi_trace"].shape[1] - 1)] = psi
            outs["psi_trace"][t, ep] = sum(float(p) for p in psi) / W  # in the kernel's order of addition
            outs["return_std_trace"][t, ep] = std_hat
    return _result(config, model, tables, outs, steps, time.perf_counter() - started, psi_all)


# ---------------------------------------------------------------------------------------------------------------
# Test phase


def sample_rollouts(result: Result, episodes: int = 100, *, trajectory_start: int | None = 0) -> Rollouts:
    """``episodes`` test trajectories per trial of the final options, plus one recorded trajectory per trial.

    :func:`safevar.tabular.rollouts.sample_option_rollouts` with the result's options, seed, gamma and time limit.
    """
    config = result.config
    return sample_option_rollouts(
        result.model, result.intra_policy, result.termination, result.option_policy, episodes, seed=config.seed,
        gamma=config.gamma, max_steps=config.max_steps, trajectory_start=trajectory_start,
    )  # fmt: skip


def cell_visits(model: TabularModel, intra_policy, termination, option_policy) -> tuple[NDArray, NDArray]:
    """``(visits [S], reach [S])`` of one trial's options, exactly: the expected visits per episode of each state, and
    the probability that an episode enters it (both 0 for terminal states), without the time limit.

    With ``G = (I - P)^-1`` on the live pairs ``z = (s, w)`` of :func:`option_model.option_model` and
    ``n = start G`` their expected visits, the first entry into the pairs ``A`` of a state has the distribution
    ``e`` with ``n_A = e G_AA`` (after entering at ``a`` the chain visits ``A`` ``G[a, A]`` times in expectation),
    so ``reach = sum(n_A G_AA^-1)``; ``visits / reach`` is how long an episode that enters the state stays or
    comes back there.
    """
    from safevar.tabular import option_model

    S, W, _ = intra_policy.shape
    aug = option_model.option_model(model, termination, option_policy)
    P = np.einsum("za,zay->zy", option_model.flat_policy(intra_policy), aug.P)
    live = np.flatnonzero(~aug.terminal)
    G = np.linalg.inv(np.eye(live.size) - P[np.ix_(live, live)])
    n = aug.start[live] @ G
    pos = np.full(S * W, -1)
    pos[live] = np.arange(live.size)
    visits, reach = np.zeros(S), np.zeros(S)
    for s in np.flatnonzero(~model.terminal):
        k = pos[s * W + np.arange(W)]
        visits[s] = n[k].sum()
        reach[s] = np.linalg.solve(G[np.ix_(k, k)].T, n[k]).sum()
    return visits, reach
