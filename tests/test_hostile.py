"""Hostile and unusual input on every command, as a new user gives it: each must end with exit status 2 (1 where
jobs of a run failed), one line on stderr and no traceback, and a run already on disk must keep every byte
(sha256 of each file before and after). Strange but harmless input is accepted.

The commands run in this process (``cli.main``); a second process holding a run's lock is a real subprocess.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from safevar import cli, io, sweep
from safevar.paper import reproduce
from safevar.runs import rundir
from safevar.sweep import status

TINY = ["--trials", "2", "--episodes", "5"]
TINY_PPO = [
    "--env",
    "Pendulum-v1",
    "--total-steps",
    "256",
    "--num-envs",
    "2",
    "--num-steps",
    "64",
    "--workers",
    "1",
]
TINY_SWEEP = """name = "tiny"
[[experiment]]
name = "ac"
algorithm = "safe-ac"
test_episodes = 2
[experiment.config]
trials = 2
episodes = 5
[experiment.grid]
psi = [0.0, 0.1]
"""


def digest(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root``, by relative path."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def one_line_error(capsys, argv: list[str], code: int = 2) -> str:
    """Run ``safevar argv`` and check it ends with ``code``, a single line on stderr and no traceback."""
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == code, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("safevar"), err
    return lines[0]


@contextlib.contextmanager
def held_by_another_process(out: Path):
    """A second safevar process holding the lock of run directory ``out`` (released when it is killed)."""
    code = (
        "import sys, time\nfrom safevar.runs.rundir import run_lock\n"
        "with run_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(120)\n"
    )
    process = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "held"
        yield process.pid
    finally:
        process.kill()
        process.wait()
        process.stdout.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A finished ``train safe-ac`` run: the results every hostile command below must leave alone."""
    out = tmp_path_factory.mktemp("user") / "run"
    assert cli.main(["train", "safe-ac", *TINY, "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture()
def untouched(run):
    """Checks, after the test, that the run on disk is byte for byte what it was."""
    before = digest(run)
    yield run
    assert digest(run) == before


# ------------------------------------------------------------------------------------- results destroyed
def test_reproduce_never_replaces_a_train_run(capsys, untouched):
    line = one_line_error(capsys, ["reproduce", "fig1", "--out", str(untouched)])
    assert "not an earlier 'reproduce fig1'" in line
    line = one_line_error(capsys, ["reproduce", "oc", "--out", str(untouched)])
    assert "not an earlier 'reproduce oc'" in line
    one_line_error(capsys, ["reproduce", "--out", str(untouched)])  # all: it would write into the run
    assert not (untouched / "fig1").exists()


def test_reproduce_replaces_its_own_earlier_reproduction_only(run):
    experiment = reproduce._experiment("fig1")
    configs = [config for config, _ in experiment.points]
    record = rundir.config_record(
        "safe-ac", configs[0], [c["psi"] for c in configs], "safevar/FourRooms-v0", {},
        experiment.options["test_episodes"],
    )  # fmt: skip
    assert reproduce._same_config(record, experiment)  # a reproduction from before made_by
    assert not reproduce._same_config({**record, "config": {**record["config"], "trials": 2}}, experiment)
    assert not reproduce._same_config(io.read_json(run / "config.json"), experiment)


def test_a_second_train_on_the_same_out_is_refused_while_the_first_runs(tmp_path, capsys):
    out = tmp_path / "new"
    with held_by_another_process(out) as pid:
        line = one_line_error(capsys, ["train", "safe-ac", *TINY, "--out", str(out)])
    assert "in use by another safevar process" in line and str(pid) in line
    assert not out.exists()


def test_the_lock_goes_with_the_process_that_held_it(tmp_path):
    out = tmp_path / "new"
    with held_by_another_process(out):
        pass  # killed: the OS let go of its lock
    with rundir.run_lock(out), rundir.run_lock(out):  # free again, and it nests within one process
        pass
    assert not (tmp_path / ".new.lock").exists()


def test_a_folder_filled_while_a_run_trained_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="was filled by another program"):
        with rundir.staged_run(out) as stage:
            (stage / "result.json").write_text("mine")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")
    assert (out / "theirs.txt").read_text() == "theirs" and sorted(os.listdir(out)) == ["theirs.txt"]
    (kept,) = tmp_path.glob("out.kept-*")
    assert (kept / "result.json").read_text() == "mine"


# --------------------------------------------------------------------------------------------- non-finite
@pytest.mark.parametrize("algorithm", ["safe-ac", "safe-oc"])
def test_a_huge_psi_stops_with_the_quantity_and_the_episode(tmp_path, capsys, algorithm):
    out = tmp_path / "big"
    line = one_line_error(capsys, ["train", algorithm, *TINY, "--psi", "1e308", "--out", str(out)], code=1)
    assert "theta became non-finite" in line and "in episode 1 of trial 0" in line
    assert not out.exists() and os.listdir(tmp_path) == []


@pytest.mark.deep
def test_safe_ppo_with_a_huge_psi_stops_with_the_advantage_and_the_step(tmp_path, capsys):
    pytest.importorskip("torch")
    out = tmp_path / "big"
    line = one_line_error(
        capsys, ["train", "safe-ppo", *TINY_PPO, "--psi", "1e308", "--out", str(out)], code=1
    )
    assert "the policy advantage A_V - psi * A_sigma overflowed" in line and "at step 128" in line
    assert not (out / "summary.json").exists()
    assert not list(out.rglob("result.npz")) and not list(out.rglob("checkpoint.pt"))
    with held_by_another_process(out):  # two --resume of one run at once: the second is refused
        line = one_line_error(capsys, ["train", "safe-ppo", "--resume", "--out", str(out)])
    assert "in use by another safevar process" in line


# ----------------------------------------------------------------------------------------------- paths
def test_bad_output_paths_are_one_line_errors(tmp_path, capsys, monkeypatch, untouched):
    line = one_line_error(capsys, ["train", "safe-ac", *TINY, "--out", str(untouched / "config.json" / "x")])
    assert "config.json is a file, not a folder" in line
    line = one_line_error(capsys, ["train", "safe-ac", *TINY, "--out", str(tmp_path / ("a" * 250))])
    assert "too long" in line
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.chdir(empty)
    assert "current directory" in one_line_error(capsys, ["train", "safe-oc", *TINY, "--out", "."])
    assert "current directory" in one_line_error(capsys, ["reproduce", "fig1", "--out", ".."])
    one_line_error(capsys, ["sweep", "no-such-sweep", "--out", str(tmp_path / "s")])
    assert sorted(os.listdir(tmp_path)) == ["empty"] and os.listdir(empty) == []


def test_an_odd_but_valid_name_is_accepted(tmp_path, capsys):
    out = tmp_path / "my run ü #1"
    assert cli.main(["train", "safe-ac", *TINY, "--psi", "0", "--out", str(out)]) == 0
    assert capsys.readouterr().err == ""  # no progress bars in a log: stderr is not a terminal
    assert (out / "summary.json").is_file()


# ------------------------------------------------------------------------------------------- bad files
def test_truncated_archives_are_named(tmp_path, capsys, untouched):
    copy = tmp_path / "copy"
    shutil.copytree(untouched, copy)
    data = (copy / "returns.npz").read_bytes()
    (copy / "returns.npz").write_bytes(data[: len(data) // 2])
    line = one_line_error(capsys, ["report", str(copy), "--out", str(tmp_path / "report")])
    assert "returns.npz is not a readable .npz archive" in line
    assert not (tmp_path / "report").exists()

    (tmp_path / "tiny.toml").write_text(TINY_SWEEP)
    sweep_out = tmp_path / "sweep"
    assert cli.main(["sweep", str(tmp_path / "tiny.toml"), "--out", str(sweep_out), "--workers", "1"]) == 0
    capsys.readouterr()
    (result,) = list(sweep_out.rglob("psi0/result.npz")) or list(sweep_out.rglob("result.npz"))[:1]
    result.write_bytes(result.read_bytes()[:100])
    before = digest(sweep_out / "ac")
    line = one_line_error(capsys, ["sweep", str(tmp_path / "tiny.toml"), "--out", str(sweep_out), "--resume"])
    assert "result.npz is not a readable .npz archive" in line
    assert digest(sweep_out / "ac") == before
    with held_by_another_process(sweep_out):
        assert "in use" in one_line_error(capsys, ["sweep", str(tmp_path / "tiny.toml"), "--out", str(sweep_out),
                                                   "--resume"])  # fmt: skip


def test_status_and_evaluate_of_a_folder_that_is_not_theirs(capsys, untouched):
    one_line_error(capsys, ["status", str(untouched)])
    one_line_error(capsys, ["status", str(untouched / "no-such-folder")])
    one_line_error(capsys, ["env", "--layout", str(untouched / "summary.json")])


def test_status_names_a_job_of_several_trials_by_its_range():
    job = {"id": "safe-ppo/psi0/trial-0", "trials": list(range(20))}
    assert status.job_name(job) == "safe-ppo/psi0/trial-0..19"
    assert status.job_name({"id": "safe-ppo/psi0/trial-4", "trials": [4]}) == "safe-ppo/psi0/trial-4"
    assert status.job_name({"id": "ac/psi0", "trials": []}) == "ac/psi0"


# -------------------------------------------------------------------------------------- environments
BROKEN_MODULE = "raise RuntimeError('this module is broken')\n"


@pytest.mark.parametrize(
    "command",
    [["train", "safe-ac", *TINY], ["train", "safe-oc", *TINY], ["env"]],
    ids=["safe-ac", "safe-oc", "env"],
)
def test_an_env_module_that_does_not_import(tmp_path, capsys, monkeypatch, command):
    (tmp_path / "broken_env_module.py").write_text(BROKEN_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = ["--out", str(tmp_path / "out")]
    line = one_line_error(capsys, [*command, "--env", "no_such_module_xyz:MyEnv-v0", *out])
    assert "no_such_module_xyz" in line
    line = one_line_error(capsys, [*command, "--env", "broken_env_module:MyEnv-v0", *out])
    assert "broken_env_module" in line and "this module is broken" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.deep
@pytest.mark.parametrize("algorithm", ["safe-ppo", "deep-safe-oc"])
def test_deep_agents_check_the_env_module_and_the_seed_up_front(tmp_path, capsys, algorithm):
    pytest.importorskip("torch")
    out = tmp_path / "out"
    assert "no_such_module_xyz" in one_line_error(
        capsys, ["train", algorithm, "--env", "no_such_module_xyz:MyEnv-v0", "--out", str(out)]
    )
    for seed in ("-1", str(2**63)):
        line = one_line_error(
            capsys, ["train", algorithm, "--env", "Pendulum-v1", "--seed", seed, "--out", str(out)]
        )
        assert "seed must be from 0 to 2**63 - 1" in line
    assert not out.exists()


@pytest.mark.deep
def test_mujoco_deprecation_of_gymnasiums_own_xml_is_not_printed(capfd):
    pytest.importorskip("mujoco")
    from safevar.deep.envs import make_env

    make_env("HalfCheetah-v5").close()
    assert "settotalmass" not in capfd.readouterr().err


# -------------------------------------------------------------------------------- disk full, umask
def test_a_full_disk_is_one_line_and_leaves_nothing_partial(tmp_path, capsys, monkeypatch, untouched):
    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io.os, "fsync", full)
    out = tmp_path / "out"
    rc = cli.main(["train", "safe-ac", *TINY, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc in (1, 2) and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "no space left on device" in err.lower()
    assert os.listdir(tmp_path) == []  # no run, no staging folder, no temporary file


@pytest.mark.deep
def test_a_checkpoint_on_a_full_disk_is_enospc_and_no_file(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from safevar.deep.checkpoint import save_checkpoint

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io.os, "fsync", full)
    with pytest.raises(OSError) as caught:
        save_checkpoint(tmp_path / "checkpoint.pt", {"step": 1})
    assert caught.value.errno == errno.ENOSPC and os.listdir(tmp_path) == []


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_files_and_folders_follow_the_umask(tmp_path, capsys, mask):
    previous = os.umask(mask)
    try:
        assert io.umask() == mask
        out = tmp_path / "out"
        assert cli.main(["train", "safe-ac", *TINY, "--psi", "0", "--out", str(out)]) == 0
    finally:
        os.umask(previous)
    capsys.readouterr()
    assert stat.S_IMODE(out.stat().st_mode) == 0o777 & ~mask
    for path in out.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask, path


# ------------------------------------------------------------------------------------ what users tripped
def test_reproduce_fig3_does_not_start_hours_of_work_without_scale(tmp_path, capsys):
    out = tmp_path / "fig3"
    line = one_line_error(capsys, ["reproduce", "fig3", "--out", str(out)])
    assert "--scale full" in line and "95 trials x 1,000,000 environment steps" in line
    assert not out.exists()


def test_help_lists_every_shipped_sweep_and_says_what_all_is(capsys):
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split()).replace("- ", "-")
    for name in sweep.shipped_names():
        assert name.removesuffix(".toml") in text
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--help"])
    assert "all: fig1 and oc" in " ".join(capsys.readouterr().out.split())


def test_the_makefile_says_and_does_the_same_about_torch():
    make = shutil.which("make")
    if make is None:
        pytest.skip("no make")
    root = Path(__file__).resolve().parents[1]

    def dry(*extra: str) -> str:
        return subprocess.run([make, "-n", "-B", "install", *extra], cwd=root, capture_output=True, text=True,
                              check=True).stdout  # fmt: skip

    default = dry()
    assert "pip install --quiet torch==2.13.0" in default and "--index-url" not in default
    assert "pip's default index" in default
    cpu = dry("TORCH_INDEX=https://example.org/whl/cpu")
    assert "torch==2.13.0 --index-url https://example.org/whl/cpu" in cpu
