"""``safevar reproduce [fig1|oc|all]``: the paper's experiments with the paper's settings.

Each target is data: a sweep file shipped in the package (``safevar/experiments/sweeps/reproduce-<target>.toml``,
also runnable with ``safevar sweep reproduce-fig1``), run here in this process into a staged run directory.

- ``fig1``: Safe Actor-Critic in Four Rooms, psi in {0, 0.05, 0.1}, 50 trials x 2000 episodes (Fig. 1).
- ``oc``: Safe Option-Critic in Four Rooms (Figs. 2, 4 and 5).
- ``fig3``: Safe PPO on MuJoCo (Fig. 3) at the paper's number of trials, with its statistics
  (:mod:`safevar.experiments.fig3`; ``--scale full`` takes hours, ``--scale quick`` minutes; ``--resume``).
- ``all`` (the default, and ``make reproduce``): ``fig1`` and ``oc``, in ``DIR/fig1`` and ``DIR/oc`` (not ``fig3``,
  which needs hours).

The runs are seeded and deterministic, so reproducing into a directory that holds an earlier reproduction replaces
it (only after the new run has finished).
"""

from __future__ import annotations

import argparse
import importlib
import shutil
from pathlib import Path

from safevar.experiments.rundir import staged_run

TARGETS = ("fig1", "oc", "fig3", "all")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target", nargs="?", default="all", choices=TARGETS, help="what to reproduce (default all)"
    )
    parser.add_argument("--out", help="output directory (default results/reproduce; results/fig3 for fig3)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    from safevar.experiments import fig3

    fig3.add_arguments(parser)


def run_target(target: str, out: Path, progress: bool = True, overwrite: bool = False) -> dict:
    """Run the shipped sweep ``reproduce-<target>.toml`` (one experiment) into the run directory ``out``."""
    from safevar.experiments import algorithms, sweep

    name = f"reproduce-{target}.toml"
    (experiment,) = sweep.parse(sweep.shipped_sweep(name), name).experiments
    with staged_run(out, overwrite) as stage:
        summary = sweep.run_here(experiment, stage, stage / ".jobs", progress=progress)
        shutil.rmtree(stage / ".jobs")
    importlib.import_module(algorithms.REGISTRY[experiment.algorithm]).print_summary(summary, out)
    return summary


def fig1(out: Path, progress: bool = True) -> dict:
    return run_target("fig1", out, progress=progress, overwrite=_ours(out))


def oc(out: Path, progress: bool = True) -> dict:
    return run_target("oc", out, progress=progress, overwrite=_ours(out))


def _ours(out: Path) -> bool:
    """An existing directory may be replaced only when it is an earlier reproduction (it has our config.json)."""
    return not out.exists() or (out / "config.json").is_file()


def run(args: argparse.Namespace) -> int:
    if args.target == "fig3":
        return _fig3(args, Path(args.out or "results/fig3"))
    given = [
        f"--{name}" for name in ("scale", "resume", "workers", "redraw", "finished") if getattr(args, name)
    ]
    if given:
        raise ValueError(f"{', '.join(given)} apply to 'reproduce fig3' only")
    out = Path(args.out or "results/reproduce")
    if args.target in ("fig1", "all"):
        fig1(out / "fig1" if args.target == "all" else out, progress=not args.quiet)
    if args.target in ("oc", "all"):
        oc(out / "oc" if args.target == "all" else out, progress=not args.quiet)
    return 0


def _fig3(args: argparse.Namespace, out: Path) -> int:
    from safevar.experiments import fig3

    if args.redraw is not None:
        roots = (
            sorted(p for p in Path(args.redraw).iterdir() if p.is_dir()) if Path(args.redraw).is_dir() else []
        )
        if not roots:
            raise FileNotFoundError(
                f"--redraw {args.redraw}: no environment folders (psi-*/trial-*/ trees) in it"
            )
        summaries = {root.name: fig3.analyse(root, out / root.name) for root in roots}
    elif args.finished:
        summaries = fig3.export_finished(out, progress=not args.quiet)
    else:
        summaries = fig3.reproduce(
            out, args.scale or "full", resume=args.resume, workers=args.workers, progress=not args.quiet
        )
    fig3.print_summary(summaries)
    return 0
