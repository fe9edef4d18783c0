"""Safe OC trials trapped in a cell (default the top-left corner): how fast the intra-option policies saturated.

Trains one batch (the defaults unless ``--set``), samples the test phase and calls a trial trapped when its options
spend more than ``--steps`` steps an episode in ``--cell``. Prints, at a few episodes of training, for the trapped
trials and the others: how greedy the options are in ``--room`` (the mean over its free cells and the options of
``max_a pi(a|s, w)``) and the mean ``Q_Omega`` there; at the end, for the trapped trials' cell: the greedy action's
probability, its ``Q_U`` and the other actions', the fewest updates of any of its (option, action) pairs, and how
many options push into a wall there. Not a test.

    PYTHONPATH=src .venv/bin/python benchmarks/safe_oc_trap.py [--psi 0.01] [--trials 30] [--set temperature=0.1]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from safevar.envs.model import make_model
from safevar.tabular import safe_oc

SNAPSHOTS = (50, 100, 200, 500, 1000, 1500, 2000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--psi", type=float, default=0.01)
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cell", default="1,1", help="row,column of the trap")
    parser.add_argument(
        "--room", default="1,1,5,5", help="rows and columns top,left,bottom,right of its room"
    )
    parser.add_argument(
        "--steps", type=float, default=5.0, help="test steps an episode in the cell that trap"
    )
    parser.add_argument("--set", nargs="*", default=[], help="name=value overrides of safe_oc.Config fields")
    args = parser.parse_args()
    fields = {f.name for f in dataclasses.fields(safe_oc.Config)}
    overrides = {}
    for item in args.set:
        name, value = item.split("=", 1)
        if name not in fields:
            raise SystemExit(f"unknown Config field {name!r}")
        overrides[name] = type(getattr(safe_oc.Config(), name))(value)
    config = safe_oc.Config(psi=args.psi, trials=args.trials, seed=args.seed, **overrides)
    model = make_model(safe_oc.DEFAULT_ENV)
    index = {tuple(c): i for i, c in enumerate(model.cells.tolist())}
    cell = index[tuple(int(x) for x in args.cell.split(","))]
    top, left, bottom, right = (int(x) for x in args.room.split(","))
    room = [index[(r, c)] for r in range(top, bottom + 1) for c in range(left, right + 1)
            if (r, c) in index and not model.frozen[index[(r, c)]]]  # fmt: skip
    snaps = {}

    def snapshot(done: int, result: safe_oc.Result) -> None:
        if done in SNAPSHOTS:
            greedy = result.intra_policy[:, room].max(axis=-1).mean(axis=(1, 2))
            snaps[done] = (greedy, result.q_omega[:, room].mean(axis=(1, 2)))

    result = safe_oc.train(config, model, on_chunk=snapshot)
    test = safe_oc.sample_rollouts(result, 100)
    trapped = test.visits[:, cell] / 100 > args.steps
    print(f"psi={args.psi:g}, {args.trials} trials, seed {args.seed}, overrides {overrides or 'none'}")
    print(
        f"trapped trials (> {args.steps:g} steps an episode in {args.cell}): {np.flatnonzero(trapped).tolist()}"
    )
    mean = lambda x, k: float(x[k].mean()) if k.any() else float("nan")  # noqa: E731
    print(f"{'episode':>7} | greedy in the room: trapped / others | Q_Omega in the room: trapped / others")
    for done, (greedy, q) in snaps.items():
        print(f"{done:>7} | {mean(greedy, trapped):>14.3f} / {mean(greedy, ~trapped):.3f} | "
              f"{mean(q, trapped):>16.2f} / {mean(q, ~trapped):.2f}")  # fmt: skip
    if trapped.any():
        pi, q_u = result.intra_policy[trapped][:, cell], result.q_u[trapped][:, cell]  # [k, W, A]
        best = np.take_along_axis(q_u, pi.argmax(axis=-1)[..., None], axis=-1)[..., 0]
        others = (q_u.sum(axis=-1) - best) / (q_u.shape[-1] - 1)
        weight = result.q_u_weight[trapped][:, cell].min()
        updates = (
            "over 100"
            if weight >= 1 - (1 - config.lr_critic) ** 100
            else f"{np.log1p(-weight) / np.log(1 - config.lr_critic):.0f}"
        )
        stay = model.P[cell][:, cell]  # [A]: probability of staying put, per action
        walls = stay > 0.5
        print(f"at the end, in {args.cell}: greedy probability {pi.max(axis=-1).mean():.4f}; Q_U greedy "
              f"{best.mean():.2f}, others {others.mean():.2f}; fewest updates of a pair: {updates}; options pushing "
              f"into a wall: {(pi[..., walls].sum(axis=-1) > 0.9).sum()} of {pi.shape[0] * pi.shape[1]}; "
              f"beta {result.termination[trapped][:, cell].mean():.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
