"""A small mutation-testing run: one AST mutation at a time in a throw-away copy of the tree, the given tests run
against each mutant; a mutant *survives* when the tests still pass.

    .venv/bin/python tools/mutation.py src/safevar/analysis/risk.py -- tests/test_risk.py tests/test_stats.py
    .venv/bin/python tools/mutation.py src/safevar/analysis/stats.py --functions _interval,bootstrap -- tests/...
    .venv/bin/python tools/mutation.py src/safevar/maths/returns.py --sites 41,57 -- tests/test_maths.py

The working tree is never touched: ``src``, ``tests`` and ``pyproject.toml`` are copied to a temporary folder,
which the tests import (``PYTHONPATH``). Each mutant prints one JSON line (its site number, line, the code before
and after, ``killed`` or ``survived``); the last line counts the survivors. ``--sites`` reruns chosen mutants (for
example the survivors of an earlier run, against more tests). The mutations: arithmetic operator swaps (``+ -``,
``* /``, ``** -> *``, ``// -> /``, ``% -> *``), comparison swaps (``< <=``, ``> >=``, ``== !=``, ``is`` / ``is not``,
``in`` / ``not in``), ``and`` / ``or``, a unary minus or a ``not`` dropped, numeric constants (``0 -> 1``, an int
``n -> n + 1``, a float ``x -> 2x``), ``True`` / ``False``, and the keywords ``axis=`` (to ``None``), ``ddof=``
(``0`` / ``1``) and ``keepdims=`` (to ``False``). Docstrings are left alone. mutmut does the same at scale; this is
the bounded run of the modules that compute targets, advantages, statistics and risk numbers.
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SWAP_BINARY = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.Pow: ast.Mult,
               ast.FloorDiv: ast.Div, ast.Mod: ast.Mult}  # fmt: skip
SWAP_COMPARE = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq,
                ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In}  # fmt: skip


class Mutator(ast.NodeTransformer):
    """Numbers the mutation sites of a module in a fixed order and applies the ``target``-th (None: none)."""

    def __init__(self, functions: set[str] | None, target: int | None = None) -> None:
        self.functions, self.target = functions, target
        self.count, self.inside, self.applied = 0, [], None

    def _take(self) -> bool:
        hit = self.count == self.target
        self.count += 1
        return hit

    def _active(self) -> bool:
        return self.functions is None or any(name in self.functions for name in self.inside)

    def _record(self, node: ast.AST, before: str, after: str) -> None:
        self.applied = {
            "site": self.target,
            "line": getattr(node, "lineno", None),
            "before": before,
            "after": after,
        }

    def visit_FunctionDef(self, node: ast.FunctionDef) -> ast.AST:
        self.inside.append(node.name)
        docstring = isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)
        node.args = self.visit(node.args)
        node.body = node.body[:docstring] + [self.visit(child) for child in node.body[docstring:]]
        self.inside.pop()
        return node

    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        self.generic_visit(node)
        if self._active() and type(node.op) in SWAP_BINARY and self._take():
            before = ast.unparse(node)
            node.op = SWAP_BINARY[type(node.op)]()
            self._record(node, before, ast.unparse(node))
        return node

    def visit_Compare(self, node: ast.Compare) -> ast.AST:
        self.generic_visit(node)
        for i, op in enumerate(node.ops):
            if self._active() and type(op) in SWAP_COMPARE and self._take():
                before = ast.unparse(node)
                node.ops[i] = SWAP_COMPARE[type(op)]()
                self._record(node, before, ast.unparse(node))
        return node

    def visit_BoolOp(self, node: ast.BoolOp) -> ast.AST:
        self.generic_visit(node)
        if self._active() and self._take():
            before = ast.unparse(node)
            node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
            self._record(node, before, ast.unparse(node))
        return node

    def visit_UnaryOp(self, node: ast.UnaryOp) -> ast.AST:
        self.generic_visit(node)
        if self._active() and isinstance(node.op, ast.USub | ast.Not) and self._take():
            self._record(node, ast.unparse(node), ast.unparse(node.operand))
            return node.operand
        return node

    def visit_Constant(self, node: ast.Constant) -> ast.AST:
        value = node.value
        if not self._active() or isinstance(value, str | bytes) or value is None or value is Ellipsis:
            return node
        if isinstance(value, bool):
            new = not value
        elif isinstance(value, int):
            new = value + 1
        elif isinstance(value, float):
            new = 1.0 if value == 0 else 2 * value
        else:
            return node
        if self._take():
            self._record(node, repr(value), repr(new))
            return ast.copy_location(ast.Constant(new), node)
        return node

    def visit_keyword(self, node: ast.keyword) -> ast.AST:
        self.generic_visit(node)
        if self._active() and node.arg in ("axis", "ddof", "keepdims") and self._take():
            before = f"{node.arg}={ast.unparse(node.value)}"
            if node.arg == "ddof":
                old = node.value.value if isinstance(node.value, ast.Constant) else None
                node.value = ast.Constant(0 if old == 1 else 1)
            else:
                node.value = ast.Constant(None if node.arg == "axis" else False)
            self._record(node.value, before, f"{node.arg}={ast.unparse(node.value)}")
        return node


def main() -> int:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("module", help="the module to mutate, relative to the repository root")
    parser.add_argument("--functions", help="only inside these functions (comma-separated)")
    parser.add_argument("--sites", help="only these site numbers (comma-separated)")
    parser.add_argument("--timeout", type=int, default=300, help="seconds per test run (default 300)")
    parser.add_argument("--list", action="store_true", help="list the mutation sites; run nothing")
    args = parser.parse_args(argv[:split])
    pytest_args = argv[split + 1 :]
    functions = set(args.functions.split(",")) if args.functions else None
    tree = ast.parse((ROOT / args.module).read_text(encoding="utf-8"))
    counter = Mutator(functions)
    counter.visit(copy.deepcopy(tree))
    if args.list:
        for site in range(counter.count):
            mutator = Mutator(functions, site)
            mutator.visit(copy.deepcopy(tree))
            print(json.dumps(mutator.applied))
        return 0
    if not pytest_args:
        parser.error("give the tests to run after --")
    sites = range(counter.count) if not args.sites else [int(s) for s in args.sites.split(",")]
    survived = 0
    with tempfile.TemporaryDirectory(prefix="safevar-mutation-") as scratch:
        work = Path(scratch)
        for part in ("src", "tests"):
            shutil.copytree(ROOT / part, work / part, ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copy(ROOT / "pyproject.toml", work)
        env = {**os.environ, "PYTHONPATH": str(work / "src"), "PYTHONDONTWRITEBYTECODE": "1"}
        for site in sites:
            mutator = Mutator(functions, site)
            mutant = ast.fix_missing_locations(mutator.visit(copy.deepcopy(tree)))
            (work / args.module).write_text(ast.unparse(mutant), encoding="utf-8")
            started = time.perf_counter()
            try:
                done = subprocess.run(
                    [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *pytest_args],
                    cwd=work, env=env, capture_output=True, text=True, timeout=args.timeout,
                )  # fmt: skip
                status = {0: "survived", 1: "killed"}.get(done.returncode, f"error (exit {done.returncode})")
            except subprocess.TimeoutExpired:
                status = "killed (timeout)"
            survived += status == "survived"
            print(json.dumps({**mutator.applied, "status": status,
                              "seconds": round(time.perf_counter() - started, 1)}), flush=True)  # fmt: skip
    print(f"{args.module}: {len(sites)} mutants, {survived} survived", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
