"""``safevar reproduce [fig1|oc|all]``: the paper's experiments with the paper's settings.

Each target is data: a sweep file shipped in the package (``safevar/paper/sweeps/reproduce-<target>.toml``,
also runnable with ``safevar sweep reproduce-fig1``), run here in this process into a staged run directory.

- ``fig1``: Safe Actor-Critic in Four Rooms, psi in {0, 0.05, 0.1}, 50 trials x 2000 episodes (Fig. 1).
- ``oc``: Safe Option-Critic in Four Rooms (Figs. 2, 4 and 5).
- ``fig3``: Safe PPO on MuJoCo (Fig. 3) at the paper's number of trials, with its statistics
  (:mod:`safevar.paper.fig3`; ``--scale full`` takes hours, ``--scale quick`` minutes; ``--resume``). It
  starts only with an explicit ``--scale``: without one it says what the full scale trains and stops.
- ``all`` (the default, and ``make reproduce``): ``fig1`` and ``oc``, in ``DIR/fig1`` and ``DIR/oc`` (not ``fig3``,
  which needs hours).

The runs are seeded and deterministic, so reproducing into a directory that holds an earlier reproduction of the
same target replaces it (only after the new run has finished). Its ``config.json`` says so (``"made_by":
"reproduce fig1"``); a directory from before that field counts as one when its config is the reproduction's. Any
other directory that holds something (a ``train`` run, say) is refused, and never touched.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from safevar.io import read_json, write_json
from safevar.runs.rundir import check_destination, run_lock, staged_run

CONFIG_FILE, MADE_BY = "config.json", "made_by"
RUN_FILES = (CONFIG_FILE, "sweep.json", "plan.json")  # a folder holding one of these is a run directory

TARGETS = ("fig1", "oc", "fig3", "all")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "target", nargs="?", default="all", choices=TARGETS,
        help="fig1, oc, fig3, or all: fig1 and oc, in DIR/fig1 and DIR/oc (the default; not fig3, which takes hours)",
    )  # fmt: skip
    parser.add_argument("--out", help="output directory (default results/reproduce; results/fig3 for fig3)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    from safevar.paper import fig3

    fig3.add_arguments(parser)


def run_target(target: str, out: Path, progress: bool = True, overwrite: bool = False) -> dict:
    """Run the shipped sweep ``reproduce-<target>.toml`` (one experiment) into the run directory ``out``."""
    from safevar import sweep
    from safevar.runs import algorithms

    experiment = _experiment(target)
    with staged_run(out, overwrite) as stage:
        summary = sweep.run_here(experiment, stage, stage / sweep.TRAIN_JOBS_DIR, progress=progress)
        shutil.rmtree(stage / sweep.TRAIN_JOBS_DIR)
        record = read_json(stage / CONFIG_FILE)
        write_json(
            stage / CONFIG_FILE, {"algorithm": record.get("algorithm"), MADE_BY: made_by(target), **record}
        )
    algorithms.runner(experiment.algorithm).print_summary(summary, out)
    print(f"reproduce {target}: {out}")
    return summary


def fig1(out: Path, progress: bool = True) -> dict:
    return run_target("fig1", out, progress=progress, overwrite=_ours(out, "fig1"))


def oc(out: Path, progress: bool = True) -> dict:
    return run_target("oc", out, progress=progress, overwrite=_ours(out, "oc"))


def made_by(target: str) -> str:
    """The ``made_by`` of a reproduction's ``config.json``."""
    return f"reproduce {target}"


def _experiment(target: str):
    from safevar import sweep

    name = f"reproduce-{target}.toml"
    (experiment,) = sweep.parse(sweep.shipped_sweep(name), name).experiments
    return experiment


def _ours(out: Path, target: str) -> bool:
    """Whether ``out`` may be replaced by a reproduction of ``target``: absent or empty (nothing to replace), or an
    earlier reproduction of it. Anything else that holds something is refused, with the reason."""
    check_destination(out, overwrite=True)  # a file, the current directory, a name too long: said first
    if not out.is_dir() or not any(out.iterdir()):
        return False  # nothing there to replace (a file is refused by the destination check)
    path = out / CONFIG_FILE
    record = read_json(path) if path.is_file() else None
    if isinstance(record, dict) and record.get(MADE_BY) == made_by(target):
        return True
    if isinstance(record, dict) and MADE_BY not in record and _same_config(record, _experiment(target)):
        return True  # a reproduction from before made_by: the same config, so the same numbers
    what = (
        f"a run of '{record[MADE_BY]}'" if isinstance(record, dict) and MADE_BY in record else "another run"
    )
    raise ValueError(f"--out {out} holds {what}, not an earlier 'reproduce {target}'; it is left as it is: choose "
                     "another --out")  # fmt: skip


def _same_config(record: dict, experiment) -> bool:
    """Whether a ``config.json`` is the one a reproduction of ``experiment`` writes (same algorithm, config, psi
    values and test episodes)."""
    configs = [config for config, _ in experiment.points]
    expected = {**configs[0], "psi": [config["psi"] for config in configs]}
    try:
        config = {**record["config"], "psi": [_plain(p) for p in record["config"]["psi"]]}
        expected["psi"] = [_plain(p) for p in expected["psi"]]
        return (record.get("algorithm") == experiment.algorithm and config == expected and "points" not in record
                and record.get("test_episodes") == experiment.options.get("test_episodes"))  # fmt: skip
    except (KeyError, TypeError):
        return False


def _plain(psi):
    return list(psi) if isinstance(psi, list | tuple) else psi


def run(args: argparse.Namespace) -> int:
    if args.target == "fig3":
        return _fig3(args, Path(args.out or "results/fig3"))
    given = [
        f"--{name}" for name in ("scale", "resume", "workers", "redraw", "finished") if getattr(args, name)
    ]
    if given:
        raise ValueError(f"{', '.join(given)} apply to 'reproduce fig3' only")
    out = Path(args.out or "results/reproduce")
    if args.target == "all" and any((out / name).is_file() for name in RUN_FILES):
        raise ValueError(f"--out {out} is a run directory; 'reproduce all' writes {out}/fig1 and {out}/oc, so name "
                         "another folder (it is left as it is)")  # fmt: skip
    if args.target in ("fig1", "all"):
        fig1(out / "fig1" if args.target == "all" else out, progress=not args.quiet)
    if args.target in ("oc", "all"):
        oc(out / "oc" if args.target == "all" else out, progress=not args.quiet)
    return 0


def _fig3(args: argparse.Namespace, out: Path) -> int:
    from safevar.paper import fig3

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
        scale = args.scale or (fig3.scale_of(out) if args.resume else None)
        if scale is None:
            raise ValueError(f"reproduce fig3 at the full scale trains {_fig3_size('full')}: hours. Pass --scale "
                             f"full to start it, or --scale quick ({_fig3_size('quick')}: minutes)")  # fmt: skip
        with run_lock(out):  # a second reproduction or --resume of the same folder is refused, not raced
            summaries = fig3.reproduce(
                out, scale, resume=args.resume, workers=args.workers, progress=not args.quiet
            )
    fig3.print_summary(summaries)
    print(f"reproduce fig3: {out}")
    return 0


def _fig3_size(scale: str) -> str:
    """What a fig3 scale trains, from its shipped sweep: ``95 trials x 1,000,000 steps``."""
    from safevar import sweep

    name = f"reproduce-fig3-{scale}.toml"
    experiments = sweep.parse(sweep.shipped_sweep(name), name).experiments
    trials = sum(int(e.options["trials"]) * len(e.points) for e in experiments)
    steps = sorted({int(config["total_steps"]) for e in experiments for config, _ in e.points})
    return f"{trials} trials x {' or '.join(f'{s:,}' for s in steps)} environment steps"
