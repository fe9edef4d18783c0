"""Safe OC's variance critic next to the goal over training: learned sigma against the exact variances of the options.

Trains one batch of trials on Four Rooms and, every ``--every`` episodes, evaluates each trial's current options
exactly on the chain over (state, option) pairs (``safevar.tabular.option_model`` and ``safevar.exact``). For each
cell of ``CELLS`` (the goal's two neighbours, the ring around them, one far cell) it prints and writes, averaged over
trials and weighted by the policies (``sum_w mu(w|s) sum_a pi(a|s, w) x(s, w, a)``):

- ``sigma``: the learned variance critic; ``fixed_point``: the fixed point it would converge to for the current
  options (``option_model.critic_variance`` with the exact Q); ``var_return``: the exact ``Var[G | s, w, a]``;
- ``sigma_max`` / ``fixed_point_at_max``: the largest learned sigma over the cell's (option, action) pairs and the
  fixed point of that pair, with ``visits_at_max``, that pair's exact expected visits per episode under the
  current options;
- ``q_bias``: the policy-weighted learned ``Q_U`` minus its exact value.

Not a test. ``--set name=value`` overrides a ``safe_oc.Config`` field (e.g. ``--set sigma_warmup=...``).

    PYTHONPATH=src .venv/bin/python benchmarks/safe_oc_diagnosis.py [--trials 30] [--psi 0.01] [--out DIR]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path

import numpy as np

from safevar import exact
from safevar.envs.model import make_model
from safevar.tabular import option_model, safe_oc

CELLS = {"(8, 9) below goal": (8, 9), "(6, 9) above goal": (6, 9), "(8, 8)": (8, 8), "(8, 10)": (8, 10),
         "(9, 9)": (9, 9), "(5, 9)": (5, 9), "(10, 3) far": (10, 3)}  # fmt: skip
FIELDS = ("sigma", "fixed_point", "var_return", "sigma_max", "fixed_point_at_max", "visits_at_max", "q_bias")


def measure(result: safe_oc.Result, states: dict[str, int]) -> dict[str, dict[str, float]]:
    """Every field of FIELDS for every cell, averaged over the trials of a snapshot."""
    model, config = result.model, result.config
    S, W, A = result.q_u.shape[1:]
    rows = {name: {f: [] for f in FIELDS} for name in states}
    for t in range(config.trials):
        pi, beta, mu = result.intra_policy[t], result.termination[t], result.option_policy[t]
        aug = option_model.option_model(model, beta, mu)
        ev = exact.evaluate(aug, option_model.flat_policy(pi), config.gamma, visitation=False)
        q_u, q_omega = ev.q.reshape(S, W, A), ev.v.reshape(S, W)
        fixed = option_model.critic_variance(
            model, q_u, q_omega, pi, beta, mu, config.gamma, config.gamma_bar
        )
        var_q = ev.var_q.reshape(S, W, A)
        # expected visits per episode of each (s, w), undiscounted (the options reach the goal: the chain is absorbing)
        live = ~aug.terminal
        P_pi = np.einsum("za,zay->zy", option_model.flat_policy(pi), aug.P)[np.ix_(live, live)]
        occupancy = np.zeros(S * W)
        try:
            occupancy[live] = np.linalg.solve((np.eye(live.sum()) - P_pi).T, aug.start[live])
        except np.linalg.LinAlgError:
            occupancy[:] = np.nan
        pair_visits = occupancy.reshape(S, W)[:, :, None] * pi
        weight = mu[:, :, None] * pi  # [S, W, A]
        for name, s in states.items():
            w_s = weight[s]
            learned = result.sigma[t, s]
            k = np.unravel_index(np.argmax(learned), learned.shape)
            rows[name]["sigma"].append(float((w_s * learned).sum()))
            rows[name]["fixed_point"].append(float((w_s * fixed[s]).sum()))
            rows[name]["var_return"].append(float((w_s * var_q[s]).sum()))
            rows[name]["sigma_max"].append(float(learned[k]))
            rows[name]["fixed_point_at_max"].append(float(fixed[s][k]))
            rows[name]["visits_at_max"].append(float(pair_visits[s][k]))
            rows[name]["q_bias"].append(float((w_s * (result.q_u[t, s] - q_u[s])).sum()))
    return {name: {f: float(np.nanmean(v)) for f, v in fields.items()} for name, fields in rows.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--every", type=int, default=100, help="episodes between snapshots")
    parser.add_argument("--psi", type=float, default=0.01)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], help="name=value overrides of safe_oc.Config fields")
    parser.add_argument("--out", type=Path, default=None, help="folder for diagnosis.csv and diagnosis.png")
    args = parser.parse_args()
    overrides = {}
    for item in args.set:
        name, value = item.split("=", 1)
        field = {f.name: f for f in dataclasses.fields(safe_oc.Config)}[name]
        overrides[name] = type(getattr(safe_oc.Config(), field.name))(value)
    config = safe_oc.Config(
        psi=args.psi, trials=args.trials, episodes=args.episodes, seed=args.seed, **overrides
    )
    model = make_model(safe_oc.DEFAULT_ENV)
    index = {tuple(c): i for i, c in enumerate(model.cells.tolist())}
    states = {name: index[cell] for name, cell in CELLS.items()}
    records = []

    def snapshot(done: int, result: safe_oc.Result) -> None:
        if done % args.every and done != config.episodes and done not in (50,):
            return
        for name, fields in measure(result, states).items():
            records.append({"episode": done, "cell": name, **fields})

    safe_oc.train(config, model, chunk_episodes=50, on_chunk=snapshot)
    print(f"Safe OC psi={args.psi:g}, {args.trials} trials, overrides {overrides or 'none'}")
    print(f"{'episode':>7} {'cell':<18} " + " ".join(f"{f:>18}" for f in FIELDS))
    for r in records:
        print(f"{r['episode']:>7} {r['cell']:<18} " + " ".join(f"{r[f]:>18.3f}" for f in FIELDS))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        with open(args.out / "diagnosis.csv", "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=["episode", "cell", *FIELDS])
            writer.writeheader()
            writer.writerows(
                {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()} for r in records
            )
        plot(records, args.out / "diagnosis.png", f"psi={args.psi:g}, {args.trials} trials")


def plot(records: list[dict], path: Path, subtitle: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = list(dict.fromkeys(r["cell"] for r in records))[:3]
    fig, axes = plt.subplots(1, len(cells), figsize=(5.5 * len(cells), 4.2), squeeze=False)
    for ax, cell in zip(axes[0], cells, strict=True):
        rs = [r for r in records if r["cell"] == cell]
        x = [r["episode"] for r in rs]
        for field, label in (("sigma", "learned sigma"), ("fixed_point", "its fixed point"),
                             ("var_return", "exact Var[G]"), ("sigma_max", "largest learned sigma")):  # fmt: skip
            ax.plot(x, [r[field] for r in rs], label=label)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_title(f"{cell}\n{subtitle}")
        ax.set_xlabel("episode")
        ax.set_ylabel("variance (policy-weighted, mean over trials)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
