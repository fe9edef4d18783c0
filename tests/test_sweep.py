"""The sweep engine: sweep files, the local pool and Ray giving the same numbers, a killed worker, resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safevar import sweep
from safevar.cli import main
from safevar.tabular import safe_ac

SRC = str(Path(__file__).resolve().parents[1] / "src")

TABULAR = """
name = "tiny"
[[experiment]]
name = "ac"
algorithm = "safe-ac"
test_episodes = 5
[experiment.config]
trials = 3
episodes = 20
[experiment.grid]
psi = [0.0, 0.1]
lr_sigma = [0.01, 0.02]
"""

PPO = """
[[experiment]]
name = "ppo"
algorithm = "safe-ppo"
env = "Pendulum-v1"
trials = {trials}
[experiment.config]
total_steps = {steps}
num_envs = 2
num_steps = 64
num_minibatches = 4
update_epochs = 1
max_episode_steps = 50
checkpoint_every = 2
tensorboard = false
[experiment.grid]
psi = {psis}
"""


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def one_line_error(capsys, argv) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("safevar: error:"), err
    return err


# ------------------------------------------------------------------------------------------------ sweep files
@pytest.mark.parametrize(
    ("old", "new", "line", "words"),
    [
        ('algorithm = "safe-ac"', 'algorithm = "safe-xx"', 5, "unknown algorithm 'safe-xx'"),
        ("episodes = 20", "episodez = 20", 9, "no field 'episodez'"),
        ("psi = [0.0, 0.1]", "psi = [0.0, -0.1]", 11, "psi"),
        ("lr_sigma = [0.01, 0.02]", 'lr_sigma = [0.01, "fast"]', 12, "expected float"),
        ("test_episodes = 5", "test_episodes = 5\ncolour = 1", 7, "unknown key 'colour'"),
        ("trials = 3", "trials = 2.5", 8, "expected int"),
    ],
)
def test_a_bad_sweep_file_is_one_line_naming_the_line(tmp_path, capsys, old, new, line, words):
    path = write(tmp_path, TABULAR.replace(old, new))
    err = one_line_error(capsys, ["sweep", str(path), "--out", str(tmp_path / "out")])
    assert f"{path}:{line}:" in err and words in err, err
    assert not (tmp_path / "out").exists()


def test_toml_syntax_errors_and_unknown_envs(tmp_path, capsys):
    err = one_line_error(
        capsys, ["sweep", str(write(tmp_path, 'name = "x"\nfoo = = 1\n')), "--out", str(tmp_path / "o")]
    )
    assert "not valid TOML" in err and "line 2" in err
    bad_env = TABULAR.replace('algorithm = "safe-ac"', 'algorithm = "safe-ac"\nenv = "NoSuchEnv-v0"')
    assert "NoSuchEnv" in one_line_error(capsys, ["sweep", str(write(tmp_path, bad_env)), "--check"])


def test_shipped_sweeps_parse_and_reproduce_is_the_papers_setting():
    assert {
        "example-safe-ac.toml",
        "example-safe-ppo.toml",
        "reproduce-fig1.toml",
        "reproduce-oc.toml",
    } <= set(sweep.shipped_names())
    for name in sweep.shipped_names():
        if "ppo" not in name:
            sweep.parse(sweep.shipped_sweep(name), name)
    (fig1,) = sweep.parse(sweep.shipped_sweep("reproduce-fig1"), "fig1").experiments
    assert fig1.configs() == [safe_ac.Config(psi=p) for p in (0.0, 0.05, 0.1)]
    assert fig1.options == {"test_episodes": 100}


# ------------------------------------------------------------------------------------------------- backends
def loopback_only() -> list[str]:
    """The command prefix that runs a process in a network namespace of its own, with only the loopback interface.

    Ray binds its servers to every interface and advertises the host's address even when told 127.0.0.1, so the
    Ray tests run it where 127.0.0.1 is the only address there is: nothing can reach, or be sent to, any other
    host. Where no namespace can be made (``unshare`` needs root), the Ray tests are skipped rather than run open.
    """
    prefix = ["unshare", "--net", "--", "sh", "-c", 'ip link set lo up && exec "$@"', "sh"]
    try:
        probe = subprocess.run([*prefix, "true"], capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        probe = None
    if probe is None or probe.returncode != 0:
        pytest.skip("Ray tests run only in a loopback-only network namespace (unshare --net needs root)")
    return prefix


def summary_bytes(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("summary.json"))}


def no_partial_files(out: Path) -> bool:
    return not [p for p in out.rglob("*") if p.name.endswith(".tmp") or ".partial-" in p.name]


# a small Four Rooms (2 rooms, 6 free cells): the run directories' per-cell figures draw in a moment
SMALL_MAP = 'env_kwargs = { layout = "wwwwww\\nwS wGw\\nw f fw\\nwwwwww" }'


@pytest.mark.slow
def test_local_pool_and_ray_give_the_same_summaries_bit_for_bit(tmp_path, capsys):
    pytest.importorskip("torch")  # trains Safe PPO: the deep extra
    pytest.importorskip("rliable")  # safevar report needs the stats extra
    pytest.importorskip("ray")  # the ray extra
    tabular = TABULAR.replace('algorithm = "safe-ac"\n', f'algorithm = "safe-ac"\n{SMALL_MAP}\n')
    path = write(tmp_path, tabular + PPO.format(trials=2, steps=256, psis="[0.15]"))  # 4 + 2 jobs
    one = tmp_path / "one"
    assert main(["sweep", str(path), "--out", str(one), "--workers", "1", "--quiet"]) == 0
    two = tmp_path / "two"
    assert main(["sweep", str(path), "--out", str(two), "--workers", "2", "--quiet"]) == 0
    ray = tmp_path / "ray"
    process = sweep_process(path, ray, "--backend", "ray", "--workers", "2", prefix=loopback_only())
    _, err = process.communicate(timeout=600)
    assert process.returncode == 0, err
    assert summary_bytes(one) == summary_bytes(two) == summary_bytes(ray)
    assert set(summary_bytes(one)) == {"summary.json", "ac/summary.json", "ppo/summary.json"}
    assert (one / "ac" / "returns.npz").read_bytes() == (ray / "ac" / "returns.npz").read_bytes()
    combined = json.loads((one / "summary.json").read_text())
    assert [e["name"] for e in combined["experiments"]] == ["ac", "ppo"]
    assert len(combined["experiments"][0]["summary"]["runs"]) == 4
    assert "seconds" not in json.dumps(combined)  # wall-clock figures live in timings.json only
    capsys.readouterr()
    assert main(["status", str(ray)]) == 0
    # 4 Safe AC points, and Safe PPO's 2 trials of its one psi as one batched job
    assert "5 done, 0 running, 0 failed, 0 pending (5 jobs)" in capsys.readouterr().out
    assert main(["report", str(one), "--reps", "200"]) == 0
    report = (one / "report.md").read_text()
    assert "across-trial std" in report and "psi = 0.1, lr_sigma = 0.01" in report and "p = " in report
    assert (one / "report" / "00-ac-intervals.png").stat().st_size > 1000


def sweep_process(
    path: Path, out: Path, *extra: str, prefix: list[str] | None = None, **kwargs
) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", "")}
    argv = [
        *(prefix or []),
        sys.executable,
        "-m",
        "safevar.cli",
        "sweep",
        str(path),
        "--out",
        str(out),
        "--quiet",
    ]
    argv += extra
    return subprocess.Popen(
        argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs
    )


def wait_for(condition, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status", encoding="utf-8") as handle:
            return "State:\tZ" in handle.read()  # a zombie waiting to be reaped has stopped
    except FileNotFoundError:
        return True


ITERATIONS = 16  # of the killed job: it is killed at its first checkpoint (iteration 2), well before the end


def kill_a_worker_mid_job(tmp_path: Path, backend: str) -> None:
    pytest.importorskip("torch")  # trains Safe PPO: the deep extra
    if backend == "ray":
        pytest.importorskip("ray")  # the ray extra
    path = write(tmp_path, "name = 'kill'\n" + PPO.format(trials=1, steps=128 * ITERATIONS, psis="[0.15]"))
    out = tmp_path / backend
    prefix = loopback_only() if backend == "ray" else None
    process = sweep_process(path, out, "--backend", backend, "--workers", "1", prefix=prefix)
    job = out / "jobs" / "ppo" / "psi0p15" / "trial-0"
    wait_for(lambda: (job / "checkpoint.pt").is_file() and (job / "running.json").is_file())
    pid = json.loads((job / "running.json").read_text())["pid"]
    assert pid != process.pid  # (unshare execs the driver, so process.pid is the driver's pid either way)
    os.kill(pid, signal.SIGKILL)  # mid-job: the checkpoint is there, training goes on
    _, err = process.communicate(timeout=180)
    assert process.returncode == 0, err
    done = json.loads((job / "done.json").read_text())
    assert done["attempts"] == 2 and done["pid"] != pid
    assert int(done["resumed_from_step"]["0"]) > 0  # the retry continued from the checkpoint
    assert no_partial_files(out)
    rows = (job / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + ITERATIONS  # every iteration exactly once
    clean = tmp_path / f"{backend}-clean"
    assert main(["sweep", str(path), "--out", str(clean), "--workers", "1", "--quiet"]) == 0
    assert summary_bytes(out) == summary_bytes(clean)  # the retried job's numbers are the uninterrupted ones


@pytest.mark.slow
def test_a_killed_local_worker_is_retried_from_its_checkpoint(tmp_path):
    kill_a_worker_mid_job(tmp_path, "local")


@pytest.mark.slow
def test_a_killed_ray_worker_is_retried_from_its_checkpoint(tmp_path):
    kill_a_worker_mid_job(tmp_path, "ray")


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_without_redoing_finished_jobs(tmp_path, capsys):
    pytest.importorskip("torch")  # trains Safe PPO: the deep extra
    # one trial per psi, so that each psi is a job of its own: four jobs
    path = write(
        tmp_path, "name = 'resume'\n" + PPO.format(trials=1, steps=128 * 8, psis="[0.0, 0.05, 0.1, 0.15]")
    )
    out = tmp_path / "out"
    process = sweep_process(path, out, "--workers", "1", start_new_session=True)
    states = out / "jobs" / "ppo"
    wait_for(
        lambda: len(list(states.rglob("done.json"))) >= 1 and len(list(states.rglob("running.json"))) >= 1
    )
    worker = json.loads(next(states.rglob("running.json")).read_text())["pid"]
    os.killpg(process.pid, signal.SIGKILL)  # the driver and its worker, at once
    process.communicate(timeout=30)
    wait_for(lambda: gone(worker), timeout=30)
    finished = {p: p.read_bytes() for p in states.rglob("done.json")}
    assert 1 <= len(finished) < 4
    capsys.readouterr()
    assert main(["status", str(out)]) == 0
    listing = capsys.readouterr().out
    assert f"{len(finished)} done" in listing and "interrupted" in listing
    assert main(["sweep", str(path), "--out", str(out), "--quiet"]) == 2  # refuses to overwrite
    assert main(["sweep", str(path), "--out", str(out), "--resume", "--quiet", "--workers", "2"]) == 0
    assert all(p.read_bytes() == data for p, data in finished.items())  # finished jobs were not redone
    assert len(list(states.rglob("done.json"))) == 4 and no_partial_files(out)
    other = write(tmp_path, path.read_text().replace("trials = 1", "trials = 2"), "other.toml")
    assert "different sweep" in one_line_error(capsys, ["sweep", str(other), "--out", str(out), "--resume"])


# ----------------------------------------------------------------------------------------- missing extras
def run_without(module: str, argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    code = (
        f"import sys; sys.modules[{module!r}] = None; from safevar.cli import main; sys.exit(main({argv!r}))"
    )
    env = {**os.environ, "PYTHONPATH": SRC}
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True)


@pytest.mark.parametrize(
    ("module", "argv", "extra"),
    [
        ("torch", ["train", "safe-ppo", "--env", "Pendulum-v1", "--out", "x"], "deep"),
        ("torch", ["evaluate", "."], "deep"),
        ("ray", ["sweep", "example-safe-ac", "--backend", "ray", "--out", "x"], "ray"),
    ],
)
def test_a_missing_extra_is_one_line_saying_what_to_install(tmp_path, module, argv, extra):
    done = run_without(module, argv, tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and f"pip install 'safevar[{extra}]'" in done.stderr, done.stderr
    assert not (tmp_path / "x").exists()


def test_a_plan_written_before_a_config_gained_a_field_still_resumes():
    """A field added later at its default (which keeps the old numbers) must not make an old plan 'different'."""
    import dataclasses

    from safevar.config import config_to_dict
    from safevar.runs.algorithms import get

    config = config_to_dict(get("safe-ac").config_class()())
    new = {"jobs": [{"id": "a", "algorithm": "safe-ac", "config": config, "workdir": "x"}]}
    old_config = dict(config)
    field = dataclasses.fields(get("safe-ac").config_class())[-1].name
    del old_config[field]
    old = {"jobs": [{"id": "a", "algorithm": "safe-ac", "config": old_config, "workdir": "y"}]}
    assert sweep._comparable(old) == sweep._comparable(new)
    changed = {"jobs": [{**new["jobs"][0], "config": {**config, "psi": config["psi"] + 1}}]}
    assert sweep._comparable(changed) != sweep._comparable(new)
    # the same for an experiment option added later (Safe PPO's test_episodes, default 0)
    ppo = config_to_dict(get("safe-ppo").config_class()())
    job = {"id": "b", "algorithm": "safe-ppo", "config": ppo, "workdir": "x"}
    before = {"jobs": [{**job, "options": {"trials": 20}}]}
    after = {"jobs": [{**job, "options": {"trials": 20, "test_episodes": 0}}]}
    assert sweep._comparable(before) == sweep._comparable(after)
    asked = {"jobs": [{**job, "options": {"trials": 20, "test_episodes": 100}}]}
    assert sweep._comparable(asked) != sweep._comparable(after)
