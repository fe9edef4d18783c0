"""The exact model of a finite MDP as dense arrays, and the conversion of Gymnasium's toy_text tables into it.

Every tabular agent and :mod:`safevar.exact` work on a :class:`TabularModel`, so they run on the Four Rooms domain
and on any toy_text environment (FrozenLake, CliffWalking, Taxi) alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class TabularModel:
    """A finite MDP with state-based termination.

    Attributes:
        P: ``[S, A, S']`` transition probabilities; rows of terminal states are self-loops and never used.
        reward_mean: ``[S, A, S']`` mean reward of the transition ``s, a -> s'``.
        reward_var: ``[S, A, S']`` variance of that reward (the frozen cells' Gaussian noise in Four Rooms).
        terminal: ``[S]`` True where entering the state ends the episode.
        start: ``[S]`` start-state distribution.
        grid_shape: ``(rows, cols)`` of the map, or None when the states have no geometry.
        cells: ``[S, 2]`` (row, col) of each state on the map, or None.
        frozen: ``[S]`` True for risky (frozen) states; all False when the domain has none.
        walls: ``[rows, cols]`` True where the map has a wall, or None.
        name: a label for reports.
    """

    P: NDArray[np.float64]
    reward_mean: NDArray[np.float64]
    reward_var: NDArray[np.float64]
    terminal: NDArray[np.bool_]
    start: NDArray[np.float64]
    grid_shape: tuple[int, int] | None = None
    cells: NDArray[np.int64] | None = None
    frozen: NDArray[np.bool_] = field(default=None)  # type: ignore[assignment]
    walls: NDArray[np.bool_] | None = None
    name: str = "model"

    def __post_init__(self) -> None:
        S, A, S2 = self.P.shape
        if S != S2:
            raise ValueError(f"P must be [S, A, S], got shape {self.P.shape}")
        for label in ("reward_mean", "reward_var"):
            if getattr(self, label).shape != self.P.shape:
                raise ValueError(f"{label} must have the shape of P {self.P.shape}")
        if not np.allclose(self.P.sum(axis=2), 1.0, atol=1e-9):
            raise ValueError("every row P[s, a, :] must sum to 1")
        if abs(float(self.start.sum()) - 1.0) > 1e-9:
            raise ValueError("the start distribution must sum to 1")
        if np.any(self.reward_var < 0):
            raise ValueError("reward variances must be non-negative")
        if self.frozen is None:
            object.__setattr__(self, "frozen", np.zeros(S, dtype=bool))

    @property
    def n_states(self) -> int:
        return int(self.P.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.P.shape[1])

    def expected_reward(self) -> NDArray[np.float64]:
        """``r(s, a) = sum_s' P(s'|s, a) * reward_mean(s, a, s')``."""
        return np.einsum("sat,sat->sa", self.P, self.reward_mean)

    def sparse(self) -> SparseModel:
        """The model as padded successor lists, the form the compiled samplers use."""
        S, A, _ = self.P.shape
        support = self.P > 0
        width = max(1, int(support.sum(axis=2).max()))
        next_state = np.zeros((S, A, width), dtype=np.int64)
        cum_prob = np.ones((S, A, width))
        mean = np.zeros((S, A, width))
        std = np.zeros((S, A, width))
        for s in range(S):
            for a in range(A):
                succ = np.flatnonzero(support[s, a])
                k = len(succ)
                next_state[s, a, :k] = succ
                next_state[s, a, k:] = succ[-1]
                cum_prob[s, a, :k] = np.cumsum(self.P[s, a, succ])
                cum_prob[s, a, k - 1 :] = 1.0  # guard against round-off: the last successor closes the row
                mean[s, a, :k] = self.reward_mean[s, a, succ]
                std[s, a, :k] = np.sqrt(self.reward_var[s, a, succ])
        start_cum = np.cumsum(self.start)
        start_cum[np.flatnonzero(self.start > 0)[-1] :] = 1.0
        return SparseModel(
            next_state, cum_prob, mean, std, self.terminal.copy(), start_cum, self.frozen.copy()
        )


@dataclass(frozen=True, eq=False)
class SparseModel:
    """Successor lists: ``next_state[s, a, k]`` with cumulative probability ``cum_prob[s, a, k]``."""

    next_state: NDArray[np.int64]
    cum_prob: NDArray[np.float64]
    reward_mean: NDArray[np.float64]
    reward_std: NDArray[np.float64]
    terminal: NDArray[np.bool_]
    start_cum: NDArray[np.float64]
    frozen: NDArray[np.bool_]


def from_toy_text(env) -> TabularModel:
    """Build the exact model of a Gymnasium environment that exposes toy_text's table ``P[s][a]``.

    ``P[s][a]`` is a list of ``(probability, next_state, reward, terminated)``. Termination must be a property of the
    state entered (true of FrozenLake, CliffWalking and Taxi); a state entered sometimes with and sometimes without
    termination raises ``ValueError``.
    """
    import gymnasium as gym

    base = env.unwrapped
    if not isinstance(base.observation_space, gym.spaces.Discrete) or not isinstance(
        base.action_space, gym.spaces.Discrete
    ):
        raise ValueError(
            f"{_env_name(env)} needs discrete observations and actions; it has {base.observation_space} "
            f"and {base.action_space}"
        )
    table = getattr(base, "P", None)
    if not isinstance(table, dict):
        raise ValueError(
            f"{_env_name(env)} has no toy_text transition table P; it cannot be turned into a model"
        )
    if getattr(base, "fickle_passenger", False):
        raise ValueError(f"{_env_name(env)} with fickle_passenger changes its dynamics outside its table P")
    S, A = int(base.observation_space.n), int(base.action_space.n)
    P = np.zeros((S, A, S))
    first = np.zeros((S, A, S))
    second = np.zeros((S, A, S))
    ends = np.zeros((S, A, S), dtype=bool)  # some entry s, a -> s' terminates
    goes_on = np.zeros((S, A, S), dtype=bool)  # some entry s, a -> s' does not
    for s in range(S):
        for a in range(A):
            for prob, nxt, reward, terminated in table[s][a]:
                if prob <= 0:
                    continue
                P[s, a, nxt] += prob
                first[s, a, nxt] += prob * reward
                second[s, a, nxt] += prob * reward * reward
                (ends if terminated else goes_on)[s, a, nxt] = True
    terminal = ends.any(axis=(0, 1))
    start = np.asarray(getattr(base, "initial_state_distrib", None), dtype=float)
    if start.shape != (S,):
        raise ValueError(f"{_env_name(env)} has no initial_state_distrib of {S} states")
    start = start / start.sum()
    # Only what an episode can meet matters: states reached from the start without passing a terminal state.
    reachable = start > 0
    frontier = reachable & ~terminal
    while frontier.any():
        reached = (P[frontier] > 0).any(axis=(0, 1))
        frontier = reached & ~reachable & ~terminal
        reachable |= reached
    live_sources = reachable & ~terminal
    ambiguous = np.flatnonzero(terminal & goes_on[live_sources].any(axis=(0, 1)))
    if len(ambiguous):
        raise ValueError(
            f"{_env_name(env)}: state {int(ambiguous[0])} is entered both with and without termination; "
            "safevar's models need state-based termination"
        )
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(P > 0, first / np.where(P > 0, P, 1), 0.0)
        var = np.where(P > 0, second / np.where(P > 0, P, 1) - mean**2, 0.0)
    var = np.maximum(var, 0.0)
    for s in np.flatnonzero(terminal):  # absorbing rows, by convention
        P[s] = 0.0
        P[s, :, s] = 1.0
        mean[s] = 0.0
        var[s] = 0.0
    grid_shape = cells = None
    desc = getattr(base, "desc", None)
    shape = getattr(base, "shape", None)
    if desc is not None:
        grid_shape = (int(desc.shape[0]), int(desc.shape[1]))
    elif shape is not None and len(shape) == 2:
        grid_shape = (int(shape[0]), int(shape[1]))
    if grid_shape is not None and grid_shape[0] * grid_shape[1] == S:
        cells = np.stack(np.divmod(np.arange(S), grid_shape[1]), axis=1)
    else:
        grid_shape = None
    return TabularModel(
        P=P,
        reward_mean=mean,
        reward_var=var,
        terminal=terminal,
        start=start,
        grid_shape=grid_shape,
        cells=cells,
        name=_env_name(env),
    )


def _env_name(env) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else type(env.unwrapped).__name__


def make_model(env: str | TabularModel, **env_kwargs) -> TabularModel:
    """A model from a :class:`TabularModel` (returned as is), or from a Gymnasium id made with ``env_kwargs``."""
    if isinstance(env, TabularModel):
        if env_kwargs:
            raise ValueError("environment keyword arguments apply to an environment id, not to a model")
        return env
    import gymnasium as gym

    from safevar.envs.making import make

    try:
        made = make(env, **env_kwargs)
    except gym.error.Error as exc:
        raise ValueError(f"unknown environment {env!r}: {exc}") from None
    try:
        model = getattr(made.unwrapped, "model", None)
        if isinstance(model, TabularModel):
            return model
        return from_toy_text(made)
    finally:
        made.close()
