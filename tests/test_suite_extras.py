"""The suite itself: without the optional extras every test module still collects, and what needs an extra is
skipped, not broken (``pytest.importorskip``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

# A pytest plugin that makes the extras' top-level packages unimportable, as on an install without them.
BLOCKER = """
import sys

BLOCKED = {blocked!r}


class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None


sys.meta_path.insert(0, Blocker())
"""


@pytest.mark.parametrize(
    "blocked",
    [("torch",), ("rliable", "scipy", "arch"), ("torch", "rliable", "scipy", "arch", "ray")],
    ids=["no-deep", "no-stats", "none"],
)
def test_every_test_module_collects_without_the_extras(tmp_path, blocked):
    (tmp_path / "block_extras.py").write_text(BLOCKER.format(blocked=blocked))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "block_extras", "-p", "no:cacheprovider",
         str(TESTS)],
        cwd=TESTS.parent, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "error" not in done.stdout.splitlines()[-1], done.stdout[-3000:]
