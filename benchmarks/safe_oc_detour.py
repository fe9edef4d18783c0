"""What a detour alone does to the hot-spot ratio: ideal deterministic policies, exactly, no learning.

On a map (default the paper's Four Rooms) it takes the optimal risk-neutral policy and the optimal policy of the
same MDP in which every step that starts in a frozen cell costs ``--cost`` more (a policy that keeps out of the frozen
cells where it can), and prints the largest ratios, over the free cells outside the frozen region, of the second's
expected visits per episode to the first's. Both policies go straight to the goal: any ratio above 1 is traffic
moved onto the safe way, not lingering. Not a test.

    PYTHONPATH=src .venv/bin/python benchmarks/safe_oc_detour.py [--cost 3] [--layout FILE]
"""

from __future__ import annotations

import argparse

import numpy as np

from safevar.envs.model import TabularModel, make_model


def optimal_policy(model: TabularModel, gamma: float, extra_reward: np.ndarray) -> np.ndarray:
    """A deterministic optimal policy ``[S, A]`` of the model with ``extra_reward [S]`` added to every step from s."""
    reward = model.expected_reward() + extra_reward[:, None]
    v = np.zeros(model.n_states)
    for _ in range(5000):
        q = reward + gamma * np.einsum("sat,t->sa", model.P, v)
        new = np.where(model.terminal, 0.0, q.max(axis=1))
        if np.abs(new - v).max() < 1e-10:
            break
        v = new
    policy = np.zeros((model.n_states, model.n_actions))
    policy[np.arange(model.n_states), q.argmax(axis=1)] = 1.0
    return policy


def expected_visits(model: TabularModel, policy: np.ndarray) -> np.ndarray:
    """Undiscounted expected visits per episode of every state under ``policy``."""
    P = np.einsum("sa,sat->st", policy, model.P)
    live = ~model.terminal
    visits = np.zeros(model.n_states)
    visits[live] = np.linalg.solve((np.eye(live.sum()) - P[np.ix_(live, live)]).T, model.start[live])
    return visits


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cost", type=float, default=3.0, help="extra cost of a step from a frozen cell")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--layout", default=None, help="a map file (default the paper's)")
    args = parser.parse_args()
    kwargs = {} if args.layout is None else {"layout": open(args.layout).read()}
    model = make_model("safevar/FourRooms-v0", **kwargs)
    neutral = expected_visits(model, optimal_policy(model, args.gamma, np.zeros(model.n_states)))
    safe = expected_visits(model, optimal_policy(model, args.gamma, -args.cost * model.frozen))
    free = ~model.frozen & ~model.terminal
    ratio = safe[free] / neutral[free]
    cells = model.cells[free]
    fraction = lambda n: n[model.frozen].sum() / n.sum()  # noqa: E731
    print(f"frozen-visit fraction: risk-neutral {fraction(neutral):.3f}, safe {fraction(safe):.3f}; "
          f"episode length {neutral.sum():.1f} and {safe.sum():.1f}")  # fmt: skip
    for k in np.argsort(-ratio)[:5]:
        print(f"  {tuple(int(x) for x in cells[k])}: {ratio[k]:.2f} times the risk-neutral visits")
    goal = model.cells[np.flatnonzero(model.terminal)[0]]
    near = np.abs(cells - goal).sum(axis=1) <= 2
    k = np.flatnonzero(near)[np.argmax(ratio[near])]
    print(f"within distance 2 of the goal: {ratio[k]:.2f} at {tuple(int(x) for x in cells[k])}")


if __name__ == "__main__":
    main()
