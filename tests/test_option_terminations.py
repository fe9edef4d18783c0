"""benchmarks/option_terminations.py on tabular runs: one row per trial (not per option), computed on the run's own
map, slip and rewards (its config.json), with a per-option psi printed as the command line takes it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from safevar import cli
from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, FourRoomsEnv
from safevar.runs.deep_oc_four_rooms import hallway_figures

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import option_terminations  # noqa: E402


def train(out: Path, *flags: str) -> Path:
    args = ["train", "safe-oc", "--trials", "3", "--episodes", "20", "--quiet", "--out", str(out), *flags]
    assert cli.main(args) == 0
    return out


def test_one_row_per_trial_on_the_runs_own_environment(tmp_path):
    run = train(
        tmp_path / "run",
        "--options",
        "2",
        "--psi",
        "0",
        "0,0.01",
        "--slip",
        "0.3",
        "--slip-mode",
        "neighbour",
    )
    rows = option_terminations.tabular_rows(run)
    assert [(psi, k) for psi, k, *_ in rows] == [(p, k) for p in ("0", "0,0.01") for k in range(3)]
    arrays = np.load(run / "returns.npz")
    own = FourRoomsEnv(slip=0.3, slip_mode="neighbour").model
    default = FourRoomsEnv().model
    for i in range(2):
        for k in range(3):
            tables = {n: arrays[n][i, k] for n in ("intra_policy", "termination", "option_policy")}
            shares = hallway_figures(own, FOUR_ROOMS_FROZEN, tables)
            expected = (shares["hallway_termination_share_pooled"], shares["hallway_arrival_share_pooled"])
            assert rows[3 * i + k][2:] == pytest.approx(expected, rel=1e-12)
    # the default model (slip 0.2, action mode) gives other numbers: the run's own environment is the one read
    tables = {n: arrays[n][0, 0] for n in ("intra_policy", "termination", "option_policy")}
    shares = hallway_figures(default, FOUR_ROOMS_FROZEN, tables)
    assert shares["hallway_arrival_share_pooled"] != pytest.approx(rows[0][3], rel=1e-6)


def test_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["option_terminations.py", str(tmp_path)])
    with pytest.raises(SystemExit) as exit_info:
        option_terminations.main()
    assert exit_info.value.code == 2
    assert "neither a tabular Safe OC run" in capsys.readouterr().err
