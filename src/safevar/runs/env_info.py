"""``safevar env``: an environment's map, its size, and the exact return of the uniform random policy.

Writes ``DIR/env.png`` (the map and the exact discounted visitation of the uniform policy) and
``DIR/env.json`` when ``--out`` is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from safevar import exact
from safevar.io import save_figure, write_json
from safevar.runs.rundir import add_env_arguments, model_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_env_arguments(parser)
    parser.add_argument(
        "--gamma", type=float, default=0.99, help="discount of the exact evaluation (default 0.99)"
    )
    parser.add_argument("--out", help="directory for env.png and env.json (default: print only)")


def run(args: argparse.Namespace) -> int:
    model, env_kwargs = model_from_args(args)
    policy = exact.uniform_policy(model)
    ev = exact.evaluate(model, policy, args.gamma)
    start = exact.start_return(model, policy, args.gamma)
    frozen_visits = float(ev.visitation[model.frozen].sum())
    info = {
        "env": args.env,
        "env_kwargs": {k: v for k, v in env_kwargs.items() if k != "layout"},
        "states": model.n_states,
        "actions": model.n_actions,
        "frozen_states": int(model.frozen.sum()),
        "terminal_states": np.flatnonzero(model.terminal).tolist(),
        "gamma": args.gamma,
        "uniform_policy": {
            "start_return_mean": start.mean,
            "start_return_std": start.std,
            "frozen_visitation": frozen_visits,
        },
    }
    if model.grid_shape is not None and model.walls is not None:
        print(_ascii(model))
    print(f"{args.env}: {model.n_states} states, {model.n_actions} actions, {int(model.frozen.sum())} frozen")
    print(
        f"uniform policy, gamma {args.gamma:g}: start return {start.mean:.3f} ± {start.std:.3f} (exact), "
        f"discounted visitation of frozen cells {frozen_visits:.3f}"
    )
    if args.out:
        out = Path(args.out)
        write_json(out / "env.json", info)
        if model.grid_shape is not None:
            import matplotlib.pyplot as plt

            from safevar.analysis import plots

            fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
            plots.draw_map(model, ax=axes[0], title=f"{args.env}: map (frozen in red, goal G)")
            plots.state_heatmap(
                model,
                ev.visitation,
                ax=axes[1],
                label="discounted visitation",
                title=f"Uniform policy: exact visitation, return {start.mean:.2f} ± {start.std:.2f}",
            )
            save_figure(fig, out / "env.png")
        print(
            f"wrote {out / 'env.json'}" + (f" and {out / 'env.png'}" if model.grid_shape is not None else "")
        )
    return 0


def _ascii(model) -> str:
    rows, cols = model.grid_shape
    chars = np.full((rows, cols), " ")
    chars[model.walls] = "w"
    for s, (i, j) in enumerate(model.cells):
        chars[i, j] = "G" if model.terminal[s] else ("f" if model.frozen[s] else " ")
    return "\n".join("".join(r) for r in chars)
