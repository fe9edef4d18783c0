"""benchmarks/deep_oc_liveness.py --copy-to: the copy of a finished run keeps what ``safevar report`` reads, and no
checkpoint."""

from __future__ import annotations

import sys
from pathlib import Path

from safevar.cli import main

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import deep_oc_liveness  # noqa: E402
from test_deep_safe_oc_maps import TINY  # the same tiny deep-safe-oc run flags


def test_a_copied_run_can_be_reported_again_and_holds_no_checkpoint(tmp_path, capsys):
    run = tmp_path / "runs" / "cartpole"
    args = ["train", "deep-safe-oc", "--env", "CartPole-v1", "--psi", "0", "0.1", "--out", str(run), *TINY]
    assert main(args) == 0
    assert any(run.glob("**/checkpoint.pt"))
    deep_oc_liveness.copy_small(run, tmp_path / "results")
    copy = tmp_path / "results" / "cartpole"
    assert not any(copy.glob("**/checkpoint.pt"))
    trials = {t.relative_to(run) for t in run.glob("psi-*/trial-*")}
    assert len(trials) == 2 and {p.relative_to(copy) for p in copy.glob("psi-*/trial-*/*")} == {
        t / name for t in trials for name in deep_oc_liveness.TRIAL_FILES
    }
    capsys.readouterr()
    assert main(["report", str(copy)]) == 0, capsys.readouterr().err
    assert "psi = 0.1" in (copy / "report.md").read_text()
