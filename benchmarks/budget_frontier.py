"""The std budget against the exact frontier, and against fixed psi, for tabular Safe AC and Safe OC.

For each map, three budgets B inside the frontier's std range, each agent with its ``frontier`` preset and
``std_budget = B``: the share of trials whose final policy's exact std is at most 1.05 B, and the mean over trials
of ``frontier_mean_at(B) - exact mean`` (the gap). The same seeds with fixed psi (Safe AC 0.05 and 0.1, Safe OC 0.01
and 0.03) are scored against the same budgets. Also how well the two candidate spread estimates track the exact std
of the final policies: the running std of the discounted returns (what the budget uses) and the variance critic at
the start states (sigma mapped to the start return by the law of total variance).

Maps: the paper's ``four-rooms``, ``bridge`` and ``ledge`` (the presets were tuned on these) and two made here that
no preset saw: ``corridor`` (a short frozen corridor beside a longer safe detour, one start cell, the issue's case) and
``islands`` (two frozen patches on the direct route of an open room, a start column on the left).

    .venv/bin/python benchmarks/budget_frontier.py [--trials 30] [--maps four-rooms bridge ...] [--agents safe-ac]

Writes ``benchmarks/results/budget/budget_frontier.json`` and prints the tables. Not a test.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from safevar import exact
from safevar.envs.model import make_model
from safevar.io import write_json
from safevar.tabular import option_model, safe_ac, safe_oc
from safevar.tabular.presets import PRESETS

OWN_MAPS = {
    "corridor": "\n".join(
        [
            "wwwwwwwwwww",
            "w         w",
            "w wwwwwww w",
            "wSfffffffGw",
            "wwwwwwwwwww",
        ]
    ),
    "islands": "\n".join(
        [
            "wwwwwwwwwwwww",
            "w           w",
            "wS  ff      w",
            "wS  ff  ff Gw",
            "wS      ff  w",
            "w           w",
            "wwwwwwwwwwwww",
        ]
    ),
}
FIXED_PSIS = {"safe-ac": (0.05, 0.1), "safe-oc": (0.01, 0.03)}
AGENTS = {"safe-ac": safe_ac, "safe-oc": safe_oc}
GAMMA = 0.99


def model_of(name: str):
    return make_model("safevar/FourRooms-v0", layout=OWN_MAPS.get(name, name))


def budgets_for(name: str, front: exact.Frontier) -> list[float]:
    if name == "four-rooms":
        return [7.0, 9.0, 11.0]
    low, high = useful_range(front)
    return [round(2 * (low + q * (high - low))) / 2 for q in (0.2, 0.5, 0.8)]


def useful_range(front: exact.Frontier) -> tuple[float, float]:
    """The frontier's std range where its mean is within 3 of the best (below it sit policies that rarely reach the
    goal: on ``islands`` the frontier starts at std 0.33 with mean 0)."""
    keep = front.envelope_mean >= front.envelope_mean.max() - 3.0
    return float(front.envelope_std[keep][0]), float(front.envelope_std[-1])


def final_moments(agent: str, model, result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact mean and std of each trial's final policy, and the variance critic's start-state std."""
    means, stds, critic = [], [], []
    start = model.start
    if agent == "safe-ac":
        for pi, q, sigma in zip(result.policy, result.q, result.sigma, strict=True):
            s = exact.start_return(model, pi, GAMMA)
            v, var = (pi * q).sum(-1), (pi * sigma).sum(-1)
            critic.append(start @ (var + v**2) - (start @ v) ** 2)
            means.append(s.mean)
            stds.append(s.std)
    else:
        for pi, beta, mu, q_omega, sigma in zip(
            result.intra_policy,
            result.termination,
            result.option_policy,
            result.q_omega,
            result.sigma,
            strict=True,
        ):
            s = exact.start_return(
                option_model.option_model(model, beta, mu), option_model.flat_policy(pi), GAMMA
            )
            v = (mu * q_omega).sum(-1)
            var = (mu * (pi * sigma).sum(-1)).sum(-1)
            critic.append(start @ (var + v**2) - (start @ v) ** 2)
            means.append(s.mean)
            stds.append(s.std)
    return np.array(means), np.array(stds), np.sqrt(np.maximum(critic, 0.0))


def score(means, stds, front, budget) -> dict:
    best = exact.frontier_mean_at(front, budget)
    return {
        "within_5pct": float(np.mean(stds <= 1.05 * budget)),
        "met": float(np.mean(stds <= budget)),
        "gap": float(np.mean(best - means)),
        "worst_gap": float(np.max(best - means)),
        "mean": float(means.mean()),
        "std": float(stds.mean()),
    }


def run(agent: str, model, trials: int, **fields):
    module = AGENTS[agent]
    config = module.Config(trials=trials, **{**PRESETS[agent]["frontier"], **fields})
    started = time.perf_counter()
    result = module.train(config, model)
    return result, time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--maps", nargs="+", default=["four-rooms", "bridge", "ledge", *OWN_MAPS])
    parser.add_argument("--agents", nargs="+", default=list(AGENTS))
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "budget")
    args = parser.parse_args()
    rows = []
    for name in args.maps:
        model = model_of(name)
        front = exact.frontier(model, GAMMA)
        budgets = budgets_for(name, front)
        low, high = useful_range(front)
        print(f"{name}: frontier std {low:.2f} to {high:.2f}; budgets {budgets}", flush=True)
        for agent in args.agents:
            runs = [("budget", b, {"std_budget": b}) for b in budgets]
            runs += [("fixed", p, {"psi": p}) for p in FIXED_PSIS[agent]]
            for kind, value, fields in runs:
                result, seconds = run(agent, model, args.trials, seed=args.seed, **fields)
                means, stds, critic = final_moments(agent, model, result)
                running = result.return_std_trace[:, -1]
                row = {
                    "map": name, "agent": agent, "kind": kind, "value": value, "seconds": round(seconds, 1),
                    "trials": args.trials, "seed": args.seed, "frontier_std_range": [low, high],
                    "exact_means": means.tolist(), "exact_stds": stds.tolist(),
                    "running_std_error": float(np.mean(np.abs(running - stds))),
                    "critic_std_error": float(np.mean(np.abs(critic - stds))),
                    "psi_final_mean": float(np.mean(result.psi_trace[:, -1])),
                    "scores": {f"{b:g}": score(means, stds, front, b) for b in budgets},
                }  # fmt: skip
                rows.append(row)
                own = row["scores"][f"{value:g}"] if kind == "budget" else None
                text = (
                    "" if own is None else f"within 1.05 B {own['within_5pct']:.2f}, gap {own['gap']:.2f}; "
                )
                print(
                    f"  {agent} {kind} {value:g}: {text}exact {means.mean():.2f} ± {stds.mean():.2f}; "
                    f"|running std - exact| {row['running_std_error']:.2f}, |critic std - exact| "
                    f"{row['critic_std_error']:.2f}; final psi {row['psi_final_mean']:.4f} ({seconds:.0f} s)",
                    flush=True,
                )
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "budget_frontier.json", {"rows": rows})
    print_tables(rows)


def print_tables(rows: list[dict]) -> None:
    print("\n| map | agent | B | budget: within 1.05 B | budget: gap | fixed psi: within 1.05 B / gap |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        if row["kind"] != "budget":
            continue
        b = f"{row['value']:g}"
        fixed = [
            r for r in rows if r["kind"] == "fixed" and r["map"] == row["map"] and r["agent"] == row["agent"]
        ]
        fixed_text = "; ".join(
            f"psi {r['value']:g}: {r['scores'][b]['within_5pct']:.2f} / {r['scores'][b]['gap']:.2f}"
            for r in fixed
        )
        own = row["scores"][b]
        print(
            f"| {row['map']} | {row['agent']} | {b} | {own['within_5pct']:.2f} | {own['gap']:.2f} | {fixed_text} |"
        )
    print(json.dumps({"done": len(rows)}))


if __name__ == "__main__":
    main()
