"""``safevar report`` on a copy of a deep run's trial folders without its job records and checkpoints (how results
are committed): the same report as on the run itself, from the folders' CSV files alone."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from safevar.cli import main
from test_deep_safe_oc_maps import TINY  # the same tiny deep-safe-oc run flags

PPO = [
    "--env", "Pendulum-v1", "--total-steps", "256", "--num-envs", "2", "--num-steps", "64", "--num-minibatches",
    "4", "--update-epochs", "1", "--max-episode-steps", "50", "--tensorboard", "false", "--workers", "1",
]  # fmt: skip
RUNS = {"deep-safe-oc": ["--env", "CartPole-v1", *TINY], "safe-ppo": PPO}


def copy_trials(run: Path, to: Path, names: tuple[str, ...]) -> None:
    """``to``: the run's sweep.json and, of each trial folder, the files ``names``; nothing else."""
    to.mkdir(parents=True)
    shutil.copy(run / "sweep.json", to / "sweep.json")
    for trial in run.glob("psi-*/trial-*"):
        (to / trial.relative_to(run)).mkdir(parents=True)
        for name in names:
            shutil.copy(trial / name, to / trial.relative_to(run) / name)


def report(directory: Path, capsys: pytest.CaptureFixture) -> tuple[str, str]:
    """report.md of ``directory`` with the folder's own path taken out, and what the command wrote on stderr."""
    capsys.readouterr()
    assert main(["report", str(directory), "--reps", "200"]) == 0, capsys.readouterr().err
    return (directory / "report.md").read_text().replace(str(directory), "DIR"), capsys.readouterr().err


@pytest.mark.parametrize("agent", sorted(RUNS))
def test_a_copy_without_job_records_reports_as_the_run_does(tmp_path, capsys, agent):
    run = tmp_path / "runs" / "r"
    assert main(["train", agent, "--psi", "0", "0.1", "--trials", "2", "--out", str(run), *RUNS[agent]]) == 0
    expected, _ = report(run, capsys)
    assert "psi = 0.1" in expected and "Brown-Forsythe" in expected  # two trials a point: the statistics
    for names in (("config.json", "metrics.csv", "episodes.csv"), ("config.json", "metrics.csv")):
        copy = tmp_path / f"copy-{len(names)}" / "r"
        copy_trials(run, copy, names)
        text, err = report(copy, capsys)
        assert "has no job records" in err and "trial folders" in err
        assert text == expected  # without episodes.csv too: the final score is the last row's score
    assert main(["status", str(copy)]) == 2  # no job states to show, and it says why
    assert "no job records" in capsys.readouterr().err


def test_a_copy_with_an_unfinished_trial_is_refused_in_one_line(tmp_path, capsys):
    run = tmp_path / "runs" / "r"
    argv = ["train", "deep-safe-oc", "--env", "CartPole-v1", "--psi", "0", "--out", str(run), *TINY]
    assert main(argv) == 0
    copy = tmp_path / "copy" / "r"
    copy_trials(run, copy, ("config.json", "metrics.csv"))
    metrics = copy / "psi-0" / "trial-0" / "metrics.csv"
    lines = metrics.read_text().splitlines(keepends=True)
    assert len(lines) == 3  # a header and two iterations
    metrics.write_text("".join(lines[:-1]))
    capsys.readouterr()
    assert main(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "1 of 2 iterations, an unfinished trial" in err and "Traceback" not in err
    metrics.unlink()
    assert main(["report", str(copy)]) == 2
    assert "psi-0/trial-0: no metrics.csv, and the run has no job records" in capsys.readouterr().err
    shutil.rmtree(copy / "psi-0")  # a copy of the figures and summary alone
    assert main(["report", str(copy)]) == 2
    assert "psi-0/trial-0: no such trial folder" in capsys.readouterr().err
    assert not (copy / "report.md").exists()
