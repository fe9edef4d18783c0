"""One std budget against one budget per option, and against fixed psi, for tabular Safe OC on the paper's map.

Every run is Safe OC with the ``frontier`` preset on ``safevar/FourRooms-v0`` (30 trials, seed 0, the preset's
episodes), scored exactly from each trial's final options (:func:`safevar.exact.start_return` on the option model):
the mean and std of the discounted start return, the frontier gap at a reference budget ``B_ref`` (the frontier's
best mean at std <= B_ref minus the policy's mean, averaged over trials), the distance to the frontier at the
policy's own std, the share of trials whose start std is within 1.05 B_ref, and the expected frozen-cell visits per
episode. Per option: the exact expected initiations per episode, the exact std of the return after them
(:func:`safevar.tabular.budget.exact_option_returns`), the share of trials that meet ``B_w``, the expected frozen
visits while the option runs, and the final ``psi_w``.

Which options enter the frozen hallway is read from a single-budget run's option usage (the expected frozen visits
of each option of each trial's final options): ``--usage`` prints, per trial, the option with the most frozen
visits. The options start alike, so which index takes the hallway differs from trial to trial; a per-option
budget is the only thing that tells them apart, and the tight budgets go to options 0 and 1.

    .venv/bin/python benchmarks/budget_per_option.py [--trials 30] [--runs single-9 per-option-5-20 ...]

Writes ``benchmarks/results/budget/per_option/budget_per_option.json`` and prints the table. Not a test.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from safevar import exact
from safevar.envs.model import make_model
from safevar.io import write_json
from safevar.tabular import budget, option_model, safe_oc
from safevar.tabular.presets import PRESETS

GAMMA = 0.99
# name -> (config fields, the reference budget B_ref that its start return is scored against)
RUNS = {
    "fixed-psi-0.01": ({"psi": 0.01}, 9.0),
    "fixed-psi-0.03": ({"psi": 0.03}, 7.0),
    "single-9": ({"std_budget": 9.0}, 9.0),
    "single-7": ({"std_budget": 7.0}, 7.0),
    "per-option-5-20": ({"std_budget": (5.0, 5.0, 20.0, 20.0)}, 9.0),
    "per-option-4-20": ({"std_budget": (4.0, 4.0, 20.0, 20.0)}, 7.0),
    "per-option-6-all": ({"std_budget": (6.0, 6.0, 6.0, 6.0)}, 9.0),
}
OUT = Path(__file__).parent / "results" / "budget" / "per_option" / "budget_per_option.json"


def option_frozen_visits(model, pi, beta, mu) -> np.ndarray:
    """``[W]``: the expected visits per episode of frozen cells while each option runs (no time limit)."""
    S, W, _ = pi.shape
    aug = option_model.option_model(model, beta, mu)
    P = np.einsum("za,zay->zy", option_model.flat_policy(pi), aug.P)
    live = ~aug.terminal
    visits = np.zeros(S * W)
    visits[live] = np.linalg.solve((np.eye(int(live.sum())) - P[np.ix_(live, live)]).T, aug.start[live])
    return (visits.reshape(S, W) * model.frozen[:, None]).sum(axis=0)


def score(model, front, result: safe_oc.Result, reference: float) -> dict:
    config = result.config
    starts, per_option, frozen = [], [], []
    for pi, beta, mu in zip(result.intra_policy, result.termination, result.option_policy, strict=True):
        aug = option_model.option_model(model, beta, mu)
        starts.append(exact.start_return(aug, option_model.flat_policy(pi), GAMMA))
        per_option.append(budget.exact_option_returns(model, pi, beta, mu, GAMMA))
        frozen.append(option_frozen_visits(model, pi, beta, mu))
    means, stds = np.array([s.mean for s in starts]), np.array([s.std for s in starts])
    initiations, _, option_stds = (np.array([p[i] for p in per_option]) for i in range(3))
    frozen = np.array(frozen)
    best = float(exact.frontier_mean_at(front, reference))
    row = {
        "std_budget": list(config.std_budget) if budget.per_option(config) else config.std_budget,
        "psi_start": config.psi,
        "reference_budget": reference,
        "exact_mean": float(means.mean()),
        "exact_std": float(stds.mean()),
        "frontier_gap_at_reference": float(np.mean(best - means)),
        "frontier_distance": float(np.mean(exact.frontier_distance(front, means, stds))),
        "within_5pct_of_reference_share": float(np.mean(stds <= budget.TOLERANCE * reference)),
        "frozen_visits_per_episode": float(frozen.sum(axis=1).mean()),
        "option_initiations_per_episode": initiations.mean(axis=0).tolist(),
        "option_return_std": np.nanmean(option_stds, axis=0).tolist(),
        "option_frozen_visits_per_episode": frozen.mean(axis=0).tolist(),
        "psi_final_per_option": result.psi_final.mean(axis=0).tolist(),
        "exact_mean_per_trial": means.tolist(),
        "exact_std_per_trial": stds.tolist(),
        "option_return_std_per_trial": option_stds.tolist(),
        "option_frozen_visits_per_trial": frozen.tolist(),
        "seconds": round(result.seconds, 1),
    }
    if budget.per_option(config):
        budgets = np.array(config.std_budget)
        row["option_met_share"] = [float(np.mean(option_stds[:, w] <= b)) for w, b in enumerate(budgets)]
        row["option_within_5pct_share"] = [
            float(np.mean(option_stds[:, w] <= budget.TOLERANCE * b)) for w, b in enumerate(budgets)
        ]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", nargs="+", default=list(RUNS), choices=list(RUNS))
    parser.add_argument("--usage", action="store_true", help="print each trial's most-frozen option per run")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    model = make_model("safevar/FourRooms-v0")
    front = exact.frontier(model, GAMMA)
    rows = {}
    for name in args.runs:
        fields, reference = RUNS[name]
        config = safe_oc.Config(
            trials=args.trials, seed=args.seed, **{**PRESETS["safe-oc"]["frontier"], **fields}
        )
        started = time.perf_counter()
        result = safe_oc.train(config, model)
        rows[name] = score(model, front, result, reference)
        print(f"{name}: {time.perf_counter() - started:.0f} s", flush=True)
        if args.usage:
            most = np.argmax(np.array(rows[name]["option_frozen_visits_per_trial"]), axis=1)
            print(
                f"  most-frozen option per trial: {most.tolist()} (counts {np.bincount(most, minlength=4)})"
            )
    write_json(args.out, {"trials": args.trials, "seed": args.seed, "preset": "frontier", "rows": rows})
    print(
        "\n| run | B | B_ref | exact mean | exact std | gap at B_ref | frontier distance | within 1.05 B_ref | "
        "frozen visits | psi_w (final) | std after initiations | frozen visits per option | met B_w |"
    )
    print("|---" * 13 + "|")
    fmt = lambda xs: ", ".join(f"{x:.2f}" for x in xs)  # noqa: E731
    for name, r in rows.items():
        b = r["std_budget"]
        b_text = "-" if b is None else (",".join(f"{x:g}" for x in b) if isinstance(b, list) else f"{b:g}")
        met = fmt(r["option_met_share"]) if "option_met_share" in r else "-"
        psi = ", ".join(f"{p:.3f}" for p in r["psi_final_per_option"])
        print(
            f"| {name} | {b_text} | {r['reference_budget']:g} | {r['exact_mean']:.2f} | {r['exact_std']:.2f} | "
            f"{r['frontier_gap_at_reference']:.2f} | {r['frontier_distance']:.2f} | "
            f"{r['within_5pct_of_reference_share']:.2f} | {r['frozen_visits_per_episode']:.3f} | {psi} | "
            f"{fmt(r['option_return_std'])} | {fmt(r['option_frozen_visits_per_episode'])} | {met} |"
        )
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
