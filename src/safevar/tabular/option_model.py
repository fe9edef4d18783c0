"""Fixed tabular options as a Markov chain over ``z = (s, w)``: its exact values and variance-critic fixed points.

Options ``pi(a|s, w)``, ``beta(s, w)`` and ``mu(w|s)`` induce an MDP over the augmented state ``z = s * W + w``
(:func:`option_model`) on which ``pi`` is a flat policy (:func:`flat_policy`), so :mod:`safevar.exact` gives their
values and return variances by linear solves: ``Q_U`` (action values), ``Q_Omega`` (state values) and
``Var[G | s, w, a]``. :func:`critic_variance` solves for the other fixed point that Safe OC's default variance
critic (``variance_td="critic"``) converges to.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from safevar.envs.model import TabularModel


def option_model(model: TabularModel, termination: NDArray, option_policy: NDArray) -> TabularModel:
    """The MDP over the augmented state ``z = s * W + w`` that fixed options induce.

    ``P((s', w') | (s, w), a) = P(s'|s, a) [(1 - beta(s', w)) 1[w' = w] + beta(s', w) mu(w'|s')]``, the same
    rewards, ``start(s, w) = start(s) mu(w|s)``. With the flat policy ``pi(a|s, w)`` (:func:`flat_policy`) its exact
    values are ``Q_U`` (action values), ``Q_Omega`` (state values) and the return variances ``sigma``, so
    :mod:`safevar.exact` evaluates the options exactly. This chain is Markov in ``z`` for any tabular options.
    """
    S, W = termination.shape
    switch = np.einsum("tw,tv->twv", termination, option_policy)  # [S', W, W']
    switch += (1.0 - termination)[:, :, None] * np.eye(W)[None]
    P = np.einsum("sat,twv->swatv", model.P, switch).reshape(S * W, model.n_actions, S * W)
    widen = lambda x: np.broadcast_to(x[:, None, :, :, None], (S, W, *x.shape[1:], W)).reshape(P.shape)  # noqa: E731
    start = (model.start[:, None] * option_policy).reshape(-1)
    return TabularModel(
        P=P,
        reward_mean=np.ascontiguousarray(widen(model.reward_mean)),
        reward_var=np.ascontiguousarray(widen(model.reward_var)),
        terminal=np.repeat(model.terminal, W),
        start=start / start.sum(),
        frozen=np.repeat(model.frozen, W),
        name=f"{model.name} x {W} options",
    )


def pair_visits(aug: TabularModel, policy: NDArray) -> NDArray[np.float64]:
    """The expected visits per episode of each pair ``z = s * W + w`` of :func:`option_model`'s chain under the
    flat policy ``policy`` (:func:`flat_policy`), ``[S * W]``, 0 at terminal pairs, without the time limit: one
    linear solve, ``n_live (I - P_live) = start_live``; raises ``LinAlgError`` where the options need not end an
    episode and the system is singular (it may also return non-finite values there)."""
    live = ~aug.terminal
    P_live = np.einsum("za,zay->zy", policy, aug.P)[np.ix_(live, live)]
    visits = np.zeros(aug.P.shape[0])
    visits[live] = np.linalg.solve((np.eye(int(live.sum())) - P_live).T, aug.start[live])
    return visits


def termination_flow(
    model: TabularModel, intra_policy: NDArray, termination: NDArray, option_policy: NDArray
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(arrivals, terminations)``, ``[S, W]`` each, of fixed options, exactly, per episode, without the time limit:
    ``arrivals[s', w]`` the expected number of times option w is running when the agent enters ``s'`` (before
    ``beta(s', w)`` is drawn), ``terminations = arrivals * beta``; 0 at terminal states (the episode ends there, no
    option terminates). With ``n(s, w)`` the expected visits of :func:`option_model`'s pairs,
    ``arrivals[s', w] = sum_{s, a} n(s, w) pi_w(a | s) P(s' | s, a)``."""
    S, W, _ = intra_policy.shape
    n = pair_visits(option_model(model, termination, option_policy), flat_policy(intra_policy))
    arrivals = np.einsum("sw,swa,sat->tw", n.reshape(S, W), intra_policy, model.P)
    arrivals[model.terminal] = 0.0
    return arrivals, arrivals * termination


def hallway_shares(arrivals: NDArray, terminations: NDArray, near: NDArray) -> dict[str, NDArray[np.float64]]:
    """Per option ``[W]`` (and pooled over the options, a float): the share of its expected terminations, and of
    its expected arrivals, in the states ``near`` (e.g. :func:`safevar.envs.four_rooms.hallway_states`). An option
    that ends near hallways more than it passes them has a termination share above its arrival share; an option
    that never terminates (or never runs) has NaN."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "termination_share": terminations[near].sum(0) / terminations.sum(0),
            "arrival_share": arrivals[near].sum(0) / arrivals.sum(0),
            "termination_share_pooled": float(terminations[near].sum() / terminations.sum()),
            "arrival_share_pooled": float(arrivals[near].sum() / arrivals.sum()),
        }


def hallway_beta_ratio(termination: NDArray, near: NDArray) -> dict[str, NDArray[np.float64] | float]:
    """The termination map itself, unweighted by visits: per option ``[W]`` its mean beta over the states ``near``
    divided by its mean beta over the other states (above 1: it terminates more near hallways, the Option-Critic
    picture), and pooled over the options (a float). ``termination``: ``beta(s, w)`` ``[S, W]``."""
    mask = np.zeros(termination.shape[0], dtype=bool)
    mask[near] = True
    return {
        "beta_ratio": termination[mask].mean(0) / termination[~mask].mean(0),
        "beta_ratio_pooled": float(termination[mask].mean() / termination[~mask].mean()),
    }


def flat_policy(intra_policy: NDArray) -> NDArray[np.float64]:
    """``pi(a|s, w)`` ``[S, W, A]`` as a policy ``[S * W, A]`` on :func:`option_model`'s states."""
    S, W, A = intra_policy.shape
    return np.ascontiguousarray(intra_policy.reshape(S * W, A))


def critic_variance(
    model: TabularModel,
    q_u: NDArray,
    q_omega: NDArray,
    intra_policy: NDArray,
    termination: NDArray,
    option_policy: NDArray,
    gamma: float,
    gamma_bar: float,
) -> NDArray[np.float64]:
    """``sigma [S, W, A]``: the fixed point of the variance critic that learns from the critic's TD error.

    ``sigma(s, w, a) = E[(r + gamma U(s', w) - Q_U(s, w, a))^2 + gamma_bar U_sigma(s', w)]`` with
    ``U = (1 - beta) Q_Omega + beta V``, ``V(s) = sum_w mu(w|s) Q_Omega(s, w)``, ``U_sigma`` the same mixture of
    ``sigma_Omega(s, w) = sum_a pi(a|s, w) sigma(s, w, a)`` and ``sigma_V``, and the bootstrap ending at terminal
    states: one linear solve for ``sigma_Omega``. With the exact ``Q_U`` and ``Q_Omega`` of the options it is the
    variance that the environment adds (reward noise, slips, the expectation over terminations), without the spread
    of the agent's own choice of the next option and action; with ``gamma_bar = gamma^2`` it is at most the return
    variance ``Var[G | s, w, a]``.
    """
    S, W, A = intra_policy.shape
    live = ~model.terminal
    v = (option_policy * q_omega).sum(axis=1)
    u = ((1 - termination) * q_omega + termination * v[:, None]) * live[:, None]  # U(s', w)
    target = model.reward_mean[:, None, :, :] + gamma * u.T[None, :, None, :]  # [s, w, a, s']
    local = np.einsum("sat,swat->swa", model.P, model.reward_var[:, None] + (target - q_u[..., None]) ** 2)
    local[~live] = 0.0
    aug = option_model(model, termination, option_policy)
    P = aug.P * np.repeat(live, W)[None, None, :]
    pi = flat_policy(intra_policy)
    P_pi = np.einsum("za,zay->zy", pi, P)
    sigma_omega = np.linalg.solve(
        np.eye(S * W) - gamma_bar * P_pi, (intra_policy * local).sum(axis=2).reshape(-1)
    )
    sigma = local.reshape(S * W, A) + gamma_bar * np.einsum("zay,y->za", P, sigma_omega)
    return sigma.reshape(S, W, A)
