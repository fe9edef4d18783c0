"""``safevar reproduce [fig1|oc|all]``: the paper's experiments with the paper's settings.

- ``fig1``: Safe Actor-Critic in Four Rooms, psi in {0, 0.05, 0.1}, 50 trials x 2000 episodes (Fig. 1).
- ``oc``: Safe Option-Critic in Four Rooms (Figs. 2, 4 and 5).
- ``all`` (the default, and ``make reproduce``): both, in ``DIR/fig1`` and ``DIR/oc``.

The runs are seeded and deterministic, so reproducing into a directory that holds an earlier reproduction replaces
it (only after the new run has finished).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from safevar.envs import ENV_ID
from safevar.envs.model import make_model
from safevar.experiments import safe_ac_run
from safevar.tabular import safe_ac

TARGETS = ("fig1", "oc", "all")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target", nargs="?", default="all", choices=TARGETS, help="what to reproduce (default all)"
    )
    parser.add_argument(
        "--out", default="results/reproduce", help="output directory (default results/reproduce)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def fig1(out: Path, progress: bool = True) -> dict:
    configs = [safe_ac.Config(psi=psi) for psi in safe_ac_run.PAPER_PSIS]
    model = make_model(ENV_ID)
    summary = safe_ac_run.run_sweep(configs, model, out, env=ENV_ID, overwrite=_ours(out), progress=progress)
    safe_ac_run.print_summary(summary, out)
    return summary


def oc(out: Path, progress: bool = True) -> dict:
    from safevar.experiments import safe_oc_run

    return safe_oc_run.reproduce_oc(out, progress=progress, overwrite=_ours(out))


def _ours(out: Path) -> bool:
    """An existing directory may be replaced only when it is an earlier reproduction (it has our config.json)."""
    return not out.exists() or (out / "config.json").is_file()


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.target in ("fig1", "all"):
        fig1(out / "fig1" if args.target == "all" else out, progress=not args.quiet)
    if args.target in ("oc", "all"):
        oc(out / "oc" if args.target == "all" else out, progress=not args.quiet)
    return 0
