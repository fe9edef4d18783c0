"""The sweep engine's failure paths: a job that raises, a worker that dies more often than ``--retries``, and
``--resume`` retrying a failed job, each through ``safevar sweep`` and ``safevar status``.

The failures come from an environment of the test's own (a module on the path, which the spawned workers import
as the driver does): Pendulum, except that while a mode file says ``raise`` its ``step`` raises, and while it says
``die`` it kills its own process with SIGKILL, as the kernel's OOM killer would.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")  # the jobs train Safe PPO: the deep extra

from safevar.cli import main  # noqa: E402 - after the importorskip

CHAOS_MODULE = """
import os, signal
from pathlib import Path
import gymnasium as gym

MODE = Path(__file__).with_name("chaos-mode.txt")


class Chaos(gym.Wrapper):
    def __init__(self):
        super().__init__(gym.make("Pendulum-v1"))

    def step(self, action):
        mode = MODE.read_text().strip() if MODE.is_file() else ""
        if mode == "raise":
            raise RuntimeError("chaos: the environment broke")
        if mode == "die":
            os.kill(os.getpid(), signal.SIGKILL)
        return self.env.step(action)


if "Chaos-v0" not in gym.registry:
    gym.register("Chaos-v0", entry_point=Chaos, max_episode_steps=50)
"""

EXPERIMENT = """
[[experiment]]
name = "{name}"
algorithm = "safe-ppo"
env = "{env}"
trials = 1
[experiment.config]
total_steps = 256
num_envs = 2
num_steps = 64
num_minibatches = 2
update_epochs = 1
tensorboard = false
"""


@pytest.fixture
def chaos(tmp_path, monkeypatch):
    """A sweep file with a healthy Pendulum experiment and one on the chaos env; returns (sweep, mode file)."""
    (tmp_path / "chaos_env.py").write_text(CHAOS_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    path = tmp_path / "sweep.toml"
    experiments = [
        EXPERIMENT.format(name="fine", env="Pendulum-v1"),
        EXPERIMENT.format(name="broken", env="chaos_env:Chaos-v0"),
    ]
    path.write_text('name = "failures"\n' + "".join(experiments))
    return path, tmp_path / "chaos-mode.txt"


def statuses(capsys, out: Path) -> dict[str, tuple[str, str]]:
    capsys.readouterr()
    assert main(["status", str(out)]) == 0
    rows = capsys.readouterr().out.splitlines()
    listed = {}
    for row in rows[:-1]:
        job, state, *detail = row.split(maxsplit=2)
        listed[job] = (state, detail[0] if detail else "")
    return listed


def failed_records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(out.rglob("failed.json"))]


def test_a_job_that_raises_is_recorded_failed_and_resume_retries_it(chaos, tmp_path, capsys):
    path, mode = chaos
    out = tmp_path / "out"
    mode.write_text("raise")
    argv = ["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"]
    capsys.readouterr()
    assert main(argv) == 1  # non-zero: some jobs failed
    err = capsys.readouterr().err
    assert "1 of 2 jobs failed" in err and "chaos: the environment broke" in err and "safevar status" in err
    (record,) = failed_records(out)
    assert record["reason"] == "RuntimeError: chaos: the environment broke" and record["attempt"] == 1
    listed = statuses(capsys, out)
    assert sorted(state for state, _ in listed.values()) == ["done", "failed"]
    (broken,) = [job for job in listed if job.startswith("broken")]
    assert listed[broken] == ("failed", "RuntimeError: chaos: the environment broke")
    assert not (out / "summary.json").exists()  # no summary of a sweep with a failed job
    done = {p: p.read_bytes() for p in out.rglob("done.json")}
    assert len(done) == 1  # the healthy job finished and is kept
    # fixed: --resume runs the failed job again (a fresh attempt) and leaves the finished one alone
    mode.write_text("")
    assert main([*argv, "--resume"]) == 0
    assert failed_records(out) == []
    assert all(p.read_bytes() == data for p, data in done.items())
    assert len(list(out.rglob("done.json"))) == 2 and (out / "summary.json").is_file()
    assert {state for state, _ in statuses(capsys, out).values()} == {"done"}


def test_a_worker_that_dies_more_often_than_retries_fails_its_job(chaos, tmp_path, capsys):
    path, mode = chaos
    out = tmp_path / "out"
    mode.write_text("die")
    capsys.readouterr()
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--retries", "1", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.count("died (signal 9); retrying") == 1  # one retry, then it gives up
    assert "its worker died 2 times (last: signal 9)" in err
    (record,) = failed_records(out)
    assert record["reason"] == "its worker died 2 times (last: signal 9)"
    listed = statuses(capsys, out)
    (broken,) = [job for job in listed if job.startswith("broken")]
    assert listed[broken] == ("failed", "its worker died 2 times (last: signal 9)")
    assert sorted(state for state, _ in listed.values()) == ["done", "failed"]
    # and with the env healed, --resume finishes it
    mode.write_text("")
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet", "--resume"]) == 0
    assert {state for state, _ in statuses(capsys, out).values()} == {"done"}
