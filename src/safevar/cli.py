"""The ``safevar`` command line.

Each command lives in its own module that exposes ``add_arguments(parser)`` and ``run(args) -> int``; only the
module of the command being run is imported, so ``safevar train safe-ac`` never loads torch. Algorithm flags are
generated from the algorithm's frozen config (:mod:`safevar.config`). Bad input ends with one line on stderr and
exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys
from collections.abc import Sequence

from safevar import __version__


def _commands() -> list[tuple[tuple[str, ...], str, str]]:
    """(command path, module, one-line description) of every command: ``train NAME`` for each registered
    algorithm (:data:`safevar.runs.algorithms.REGISTRY`), then the rest."""
    from safevar.runs.algorithms import REGISTRY

    train = [(("train", name), entry.module, entry.summary) for name, entry in REGISTRY.items()]
    return [COMMANDS[0], *train, *COMMANDS[1:]]


# (command path, module, one-line description); the train commands come from the registry (_commands)
COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("env",), "safevar.runs.env_info", "show an environment's map and the exact return of a policy"),
    (
        ("evaluate",),
        "safevar.runs.evaluate_run",
        "evaluate a saved Safe PPO or deep Safe OC run: mean, std, CVaR",
    ),
    (
        ("reproduce",),
        "safevar.paper.reproduce",
        "reproduce the paper's figures: fig1, oc, fig3, or all (fig1 and oc)",
    ),
    (("sweep",), "safevar.sweep", "run a sweep file: a grid of configs, local pool or Ray"),
    (("status",), "safevar.sweep.status", "list each job of a sweep: done, running, failed or pending"),
    (("report",), "safevar.report", "report.md and figures with bootstrap intervals and tests"),
]

# Modules of the optional extras: a command that needs a missing one ends with how to install it.
EXTRAS = {
    "torch": "deep", "mujoco": "deep", "tensorboard": "deep", "ray": "ray", "rliable": "stats", "arch": "stats",
    "scipy": "stats", "pandas": "stats",
}  # fmt: skip

GROUPS = {"train": "train an agent (writes a run directory)"}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as for every other bad input
        self.exit(2, f"{self.prog}: error: {message}\n")


def _selected(argv: Sequence[str]) -> tuple[str, ...] | None:
    words = [w for w in argv if not w.startswith("-")]
    for path, _, _ in _commands():
        if tuple(words[: len(path)]) == path:
            return path
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="safevar",
        description="Safe policy learning with constrained return variance.",
    )
    parser.add_argument("--version", action="version", version=f"safevar {__version__}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    top.required = True
    groups: dict[str, argparse._SubParsersAction] = {}
    selected = _selected(argv)
    for path, module, description in _commands():
        if len(path) == 1:
            sub = top.add_parser(path[0], help=description, description=description)
        else:
            if path[0] not in groups:
                group_parser = top.add_parser(path[0], help=GROUPS[path[0]], description=GROUPS[path[0]])
                groups[path[0]] = group_parser.add_subparsers(dest="subcommand", metavar="ALGORITHM")
                groups[path[0]].required = True
            sub = groups[path[0]].add_parser(path[1], help=description, description=description)
        sub.set_defaults(_module=module)
        if path == selected:
            importlib.import_module(module).add_arguments(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv)
    except ModuleNotFoundError as exc:  # a command whose flags come from an optional extra's config
        return _missing(exc)
    args = parser.parse_args(argv)
    if not sys.stderr.isatty():  # progress bars only on a terminal: never into a redirected log
        args.quiet = True
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except Exception as exc:
        return _failed(exc)
    except KeyboardInterrupt:
        print("safevar: interrupted; results already written are kept", file=sys.stderr)
        return 130


def _failed(exc: Exception) -> int:
    """The one place where a command's error becomes one line on stderr: exit status 1 when jobs of a sweep or
    run failed (the others are kept), 2 for everything else. ``SAFEVAR_TRACEBACK=1`` raises it instead."""
    if os.environ.get("SAFEVAR_TRACEBACK"):
        raise exc
    if isinstance(exc, ModuleNotFoundError):
        return _missing(exc)
    if isinstance(exc, RuntimeError):
        from safevar.sweep import JobsFailed

        if isinstance(exc, JobsFailed):
            print(f"safevar: {_one_line(exc)}", file=sys.stderr)
            return 1
    if isinstance(exc, ValueError | OSError):  # bad input, a bad file, a full disk, a path that cannot be
        print(f"safevar: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    print(f"safevar: error: {type(exc).__name__}: {_one_line(exc)} (unexpected; SAFEVAR_TRACEBACK=1 shows where)",
          file=sys.stderr)  # fmt: skip
    return 2


def _missing(exc: ModuleNotFoundError) -> int:
    """One line saying which extra to install, for a module of an optional extra; any other missing module (a
    user's environment module, say) is named as it is."""
    top = (exc.name or "").split(".")[0]
    if top not in EXTRAS:
        print(f"safevar: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    extra = EXTRAS[top]
    print(f"safevar: error: this command needs {top}, which is not installed: pip install 'safevar[{extra}]'",
          file=sys.stderr)  # fmt: skip
    return 2


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        text = f"{exc.strerror.lower() if exc.errno == errno.ENOSPC else exc.strerror}: {exc.filename}"
        if exc.filename2:
            text += f" -> {exc.filename2}"
    elif isinstance(exc, OSError) and exc.errno == errno.ENOSPC:
        text = "no space left on device"
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
