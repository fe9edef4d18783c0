"""benchmarks/option_terminations.py on tabular runs: one row per trial (not per option), computed on the run's own
map, slip and rewards (its config.json), with a per-option psi printed as the command line takes it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from safevar import cli
from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, FourRoomsEnv, hallway_states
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
    rows, durations = option_terminations.tabular_rows(run)
    assert [(r.psi, r.trial) for r in rows] == [(p, k) for p in ("0", "0,0.01") for k in range(3)]
    arrays = np.load(run / "returns.npz")
    own = FourRoomsEnv(slip=0.3, slip_mode="neighbour").model
    default = FourRoomsEnv().model
    for i in range(2):
        for k in range(3):
            tables = {n: arrays[n][i, k] for n in ("intra_policy", "termination", "option_policy")}
            shares = hallway_figures(own, FOUR_ROOMS_FROZEN, tables)
            expected = (shares["hallway_termination_share_pooled"], shares["hallway_arrival_share_pooled"])
            assert (rows[3 * i + k].ends, rows[3 * i + k].passes) == pytest.approx(expected, rel=1e-12)
    # the default model (slip 0.2, action mode) gives other numbers: the run's own environment is the one read
    tables = {n: arrays[n][0, 0] for n in ("intra_policy", "termination", "option_policy")}
    shares = hallway_figures(default, FOUR_ROOMS_FROZEN, tables)
    assert shares["hallway_arrival_share_pooled"] != pytest.approx(rows[0].passes, rel=1e-6)


def test_the_beta_ratio_is_mean_beta_near_hallways_over_mean_beta_elsewhere(tmp_path):
    run = train(tmp_path / "run", "--options", "3", "--psi", "0")
    rows, durations = option_terminations.tabular_rows(run)
    beta = np.load(run / "returns.npz")["termination"][0]  # trials, states, options
    near = np.isin(np.arange(beta.shape[1]), hallway_states(FOUR_ROOMS_FROZEN, radius=1))
    ratio = beta[:, near, :].mean(axis=1) / beta[:, ~near, :].mean(axis=1)
    np.testing.assert_allclose([r.beta_ratio for r in rows], ratio, rtol=1e-12)
    (line,) = option_terminations.psi_lines("run", rows, durations)
    assert f"beta near hallways / elsewhere {ratio.mean():.2f} (mean of 9 trial-options, " in line
    assert f"{int((ratio > 1).sum())} above 1; {int((ratio.mean(axis=1) > 1).sum())} of 3 trials" in line
    arrays = np.load(run / "returns.npz")
    steps = arrays["episode_lengths"][0, :, -20:]  # 20 episodes: all of them
    assert f"{steps.sum() / (arrays['option_switches'][0].sum() + 60):.1f} steps between changes" in line


def test_a_folder_that_is_not_a_run_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["option_terminations.py", str(tmp_path)])
    with pytest.raises(SystemExit) as exit_info:
        option_terminations.main()
    assert exit_info.value.code == 2
    assert "neither a tabular Safe OC run" in capsys.readouterr().err
