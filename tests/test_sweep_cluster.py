"""Ray on a real cluster: a node that cannot see the driver's --out, a node that dies, an address that does not
answer, a cluster without a free CPU.

The cluster is two or three Ray nodes on this machine (``ray start``), all in one network namespace whose only
interface is the loopback, and one pid namespace, so that killing its first process ends every Ray process the
tests started. The node that cannot see ``--out`` runs in a mount namespace of its own with a tmpfs over the folder
that holds ``--out`` (and its ``$TMPDIR`` inside that tmpfs). Where the namespaces cannot be made (they need root)
the tests are skipped.
"""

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
from safevar.io import read_npz
from safevar.sweep import cluster
from safevar.sweep.jobs import execute
from test_sweep import PPO, SMALL_MAP, SRC, TABULAR, loopback_only, wait_for, write

RAY_ADDRESS = "127.0.0.1:6379"  # in the tests' own network namespace: no other Ray instance can be there
TIMING_FILES = {"done.json", "timings.json", "ray.json"}  # wall-clock seconds, pids, tokens: not results
TIMING_COLUMN = "steps_per_second"


def children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from /proc), parents before their children."""
    found = []
    try:
        with open(f"/proc/{pid}/task/{pid}/children", encoding="ascii") as handle:
            kids = [int(k) for k in handle.read().split()]
    except FileNotFoundError:
        return found
    for kid in kids:
        found += [kid, *children(kid)]
    return found


def command_line(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as handle:
            return handle.read().replace(b"\0", b" ").decode(errors="replace")
    except FileNotFoundError:
        return ""


class Cluster:
    """A Ray head with no CPU (so that every job runs on the nodes the test adds) and the nodes a test adds."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": SRC,
                    "RAY_health_check_period_ms": "500", "RAY_health_check_failure_threshold": "4"}  # fmt: skip
        # pid 1 of the namespaces is `sleep`: when it dies, the kernel kills every process in them
        self.holder = subprocess.Popen(
            ["unshare", "--net", "--pid", "--fork", "--mount-proc", "--kill-child", "--", "sh", "-c",
             "ip link set lo up && exec sleep 3600"],
        )  # fmt: skip
        wait_for(lambda: children(self.holder.pid), timeout=10)
        # its own /proc too: Ray looks its processes up by the pids it is told
        self.enter = ["nsenter", "-t", str(children(self.holder.pid)[0]), "--net", "--pid", "--mount", "--"]
        self.nodes: list[subprocess.Popen] = []
        self.start(
            ["--head", "--port", RAY_ADDRESS.split(":")[1], "--num-cpus", "0", "--include-dashboard", "false"]
        )

    def start(self, args: list[str], hidden: Path | None = None) -> subprocess.Popen:
        ray = [str(Path(sys.executable).with_name("ray")), "start", *args, "--node-ip-address", "127.0.0.1",
               "--disable-usage-stats", "--object-store-memory", "100000000", "--block"]  # fmt: skip
        if hidden is None:
            argv, env = [*self.enter, *ray], self.env
        else:  # a tmpfs over `hidden`, seen by this node only; its TMPDIR (its scratch folders) inside it
            script = 'mount -t tmpfs tmpfs "$1" && mkdir "$1/tmp" && shift && exec "$@"'
            argv = [*self.enter, "unshare", "--mount", "--", "sh", "-c", script, "sh", str(hidden), *ray]
            env = {**self.env, "TMPDIR": str(hidden / "tmp")}
        node = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.nodes.append(node)
        return node

    def worker(self, cpus: int, hidden: Path | None = None) -> subprocess.Popen:
        return self.start(["--address", RAY_ADDRESS, "--num-cpus", str(cpus)], hidden)

    def raylet(self, node: subprocess.Popen) -> int:
        wait_for(lambda: any("raylet/raylet" in command_line(p) for p in children(node.pid)), timeout=60)
        return next(p for p in children(node.pid) if "raylet/raylet" in command_line(p))

    def kill(self, node: subprocess.Popen) -> None:
        """The node dies: its raylet first, then every process it started (its workers among them)."""
        with_raylet = [p for p in children(node.pid) if "raylet/raylet" in command_line(p)]
        for pid in [*with_raylet, *reversed(children(node.pid)), node.pid]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        node.wait(timeout=30)

    def sweep(self, path: Path, out: Path, *extra: str) -> subprocess.Popen:
        argv = [*self.enter, sys.executable, "-m", "safevar.cli", "sweep", str(path), "--out", str(out), "--quiet",
                "--backend", "ray", "--address", RAY_ADDRESS, *extra]  # fmt: skip
        return subprocess.Popen(argv, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def drop_workers(self) -> None:
        for node in self.nodes[1:]:
            if node.poll() is None:
                self.kill(node)
        self.nodes = self.nodes[:1]

    def close(self) -> None:
        self.holder.kill()
        self.holder.wait()
        for node in self.nodes:
            node.wait(timeout=30)


def can_make_namespaces(tmp: Path) -> str | None:
    """Why the cluster cannot be made here, or None."""
    (tmp / "probe").mkdir()
    probe = ["unshare", "--net", "--pid", "--fork", "--mount-proc", "--", "sh", "-c",
             f'ip link set lo up && mount -t tmpfs tmpfs "{tmp / "probe"}"']  # fmt: skip
    try:
        done = subprocess.run(probe, capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot run unshare: {exc}"
    if done.returncode != 0:
        return f"network, pid and mount namespaces are not permitted here (they need root): {done.stderr!r}"
    return None


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    pytest.importorskip("ray")
    tmp = tmp_path_factory.mktemp("cluster")
    why = can_make_namespaces(tmp)
    if why is not None:
        pytest.skip(why)
    made = Cluster(tmp)
    try:
        yield made
    finally:
        made.close()


@pytest.fixture
def ray_head(ray_cluster):
    """The cluster with only its head (no CPU); the nodes a test adds are killed after it."""
    yield ray_cluster
    ray_cluster.drop_workers()


def result_files(out: Path) -> dict[str, object]:
    """Every file of a sweep directory but the timing records and the resume files (checkpoints): its bytes, but
    an ``.npz``'s arrays (a zip archive records the time it was written) and a CSV's rows without its wall-clock
    column (Safe PPO's ``steps_per_second``)."""
    return {
        str(p.relative_to(out)): file_content(p)
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name not in TIMING_FILES and not cluster.is_resume_file(p)
    }


def file_content(path: Path) -> object:
    if path.suffix == ".npz":
        return npz_arrays(path)
    data = path.read_bytes()
    if path.suffix == ".csv" and TIMING_COLUMN in data.split(b"\r\n", 1)[0].decode().split(","):
        rows = [row.split(b",") for row in data.split(b"\r\n")]
        column = rows[0].index(TIMING_COLUMN.encode())
        return [row[:column] + row[column + 1 :] for row in rows]
    return data


def npz_arrays(path: Path) -> dict[str, tuple[str, tuple, bytes]]:
    """An archive's arrays, bit for bit, but its wall-clock ones (a job's ``seconds``)."""
    arrays = read_npz(path).items()
    return {k: (str(v.dtype), v.shape, v.tobytes()) for k, v in arrays if k not in sweep.TIMING_FIELDS}


# --------------------------------------------------------------------------------------------- no cluster
def test_an_address_that_does_not_answer_is_one_line_within_the_timeout(tmp_path):
    pytest.importorskip("ray")
    prefix = loopback_only()
    argv = [*prefix, sys.executable, "-m", "safevar.cli", "sweep", "example-safe-ac", "--backend", "ray",
            "--address", "127.0.0.1:1", "--connect-timeout", "5", "--out", str(tmp_path / "out")]  # fmt: skip
    started = time.monotonic()
    done = subprocess.run(
        argv, env={**os.environ, "PYTHONPATH": SRC}, capture_output=True, text=True, timeout=60
    )
    seconds = time.monotonic() - started
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "127.0.0.1:1" in done.stderr, done.stderr
    assert seconds < 5, seconds
    assert not (tmp_path / "out").exists()


def test_storage_and_connect_timeout_are_checked(tmp_path, capsys):
    from test_sweep import one_line_error

    out = str(tmp_path / "out")
    assert "--storage is for --backend ray" in one_line_error(
        capsys, ["sweep", "example-safe-ac", "--storage", str(tmp_path), "--out", out]
    )
    assert "--connect-timeout" in one_line_error(
        capsys, ["sweep", "example-safe-ac", "--backend", "ray", "--connect-timeout", "0", "--out", out]
    )
    assert not (tmp_path / "out").exists()


def test_a_job_on_a_node_that_cannot_see_out_returns_the_bytes_it_would_write_in_place(tmp_path, monkeypatch):
    """``run_task`` where the token does not match (another node): the job runs in $TMPDIR and its files come back
    with the status, the bytes that ``execute`` writes in place; ``receive`` puts them into --out."""
    text = TABULAR.replace('algorithm = "safe-ac"\n', f'algorithm = "safe-ac"\n{SMALL_MAP}\n')
    experiment = sweep.parse(text).experiments[0]
    here, there = tmp_path / "here", tmp_path / "there"
    (job, state), *_ = sweep.plan(experiment, here)
    execute(job.to_dict(), str(state))
    (there / "jobs").mkdir(parents=True)
    cluster.prepare(there, "tiny", None, None, resume=False)
    (tmp_path / "node").mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp_path / "node"))
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)  # gettempdir() reads TMPDIR again
    (job_there, state_there), *_ = sweep.plan(experiment, there)
    context = {"out": str(there), "token": "another node's", "run": "r", "storage": None}
    status = cluster.run_task(job_there.to_dict(), str(state_there), context, {})
    assert status["status"] == "done" and not (state_there / "result.npz").exists()  # ran elsewhere
    assert not list((tmp_path / "node").rglob("*.npz"))  # and cleaned up after itself
    cluster.receive(status, job_there, state_there, there)
    assert npz_arrays(state_there / "result.npz") == npz_arrays(state / "result.npz")
    assert (state_there / "done.json").is_file()


@pytest.mark.parametrize("url", ["folder", "file://", "memory://safevar-test"])
def test_a_storage_keeps_files_with_their_times(tmp_path, url):
    if url.startswith("memory"):
        pytest.importorskip("fsspec")
    url = {"folder": str(tmp_path / "s"), "file://": f"file://{tmp_path / 't'}"}.get(url, url)
    storage = cluster.open_storage(url)
    storage.check()
    storage.put("run/jobs/a/checkpoint.pt", b"one", 1_000_000_000)
    storage.put("run/jobs/b/running.json", b"two", 2_000_000_000)
    listing = storage.listing("run/jobs/a")
    assert list(listing) == ["run/jobs/a/checkpoint.pt"] and storage.get("run/jobs/a/checkpoint.pt") == b"one"
    if not url.startswith("memory"):  # a folder keeps the job's times; an object store its upload times
        assert listing["run/jobs/a/checkpoint.pt"] == 1_000_000_000
    assert storage.listing("run/jobs/none") == {}


# ------------------------------------------------------------------------------------------ on a cluster
@pytest.mark.slow
def test_a_cluster_without_a_free_cpu_is_reported_not_waited_on(ray_head, tmp_path):
    out = tmp_path / "out"
    process = ray_head.sweep(write(tmp_path, TABULAR), out, "--connect-timeout", "3")
    _, err = process.communicate(timeout=120)
    assert process.returncode == 2, err
    assert "no free CPU after 3 s" in err.splitlines()[-1] and RAY_ADDRESS in err.splitlines()[-1], err
    assert not out.exists()


@pytest.mark.slow
def test_a_node_that_cannot_see_out_sends_its_files_back(ray_head, tmp_path):
    tabular = TABULAR.replace('algorithm = "safe-ac"\n', f'algorithm = "safe-ac"\n{SMALL_MAP}\n')
    path = write(tmp_path, tabular + PPO.format(trials=2, steps=256, psis="[0.15]"))  # 4 + 1 jobs
    hidden = tmp_path / "driver"  # the driver's --out is in it; the only node with CPUs sees a tmpfs there
    hidden.mkdir()
    ray_head.worker(2, hidden=hidden)
    started = time.monotonic()
    process = ray_head.sweep(path, hidden / "out", "--workers", "2")
    _, err = process.communicate(timeout=300)
    seconds = time.monotonic() - started
    assert process.returncode == 0, err
    local = tmp_path / "local"
    assert main(["sweep", str(path), "--out", str(local), "--workers", "1", "--quiet"]) == 0
    there, here = result_files(hidden / "out"), result_files(local)
    assert set(there) == set(here) and there == here  # every file, the same bytes (summary.json included)
    assert (hidden / "out" / "summary.json").read_bytes() == (local / "summary.json").read_bytes()
    assert list(local.rglob("checkpoint.pt")) and not list((hidden / "out").rglob("checkpoint.pt"))  # remote
    print(f"two-node sweep of 5 jobs: {seconds:.1f} s")


ITERATIONS = 40  # of the job on the node that dies, which checkpoints every 2 iterations


@pytest.mark.slow
@pytest.mark.parametrize("storage", [False, True], ids=["no-storage", "storage"])
def test_a_job_on_a_node_that_dies_is_retried_elsewhere(ray_head, tmp_path, storage):
    path = write(tmp_path, "name = 'kill'\n" + PPO.format(trials=1, steps=128 * ITERATIONS, psis="[0.15]"))
    hidden = tmp_path / "driver"
    hidden.mkdir()
    out = hidden / "out"
    node = ray_head.worker(1, hidden=hidden)
    extra = ["--storage", f"file://{tmp_path / 'storage'}"] if storage else []
    process = ray_head.sweep(path, out, "--workers", "1", *extra)
    wait_for(lambda: (out / "ray.json").is_file())
    run = json.loads((out / "ray.json").read_text())["run"]
    trial = Path("jobs", "ppo", "psi0p15", "trial-0")
    # the node's scratch folder, seen through its own mount namespace
    scratch = Path(f"/proc/{ray_head.raylet(node)}/root{hidden}") / "tmp" / cluster.SCRATCH / run / trial
    watched = tmp_path / "storage" / run / trial if storage else scratch
    wait_for(lambda: (watched / "checkpoint.pt").is_file() or process.poll() is not None, timeout=180)
    assert process.poll() is None, process.communicate()
    ray_head.kill(node)
    ray_head.worker(1)  # a node that sees --out: the retry runs there
    _, err = process.communicate(timeout=300)
    assert process.returncode == 0, err
    done = json.loads((out / trial / "done.json").read_text())
    rows = (out / trial / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + ITERATIONS  # every iteration once
    if storage:  # the retry continued from the checkpoint the dead node had copied to the storage
        assert done["attempts"] == 2 and int(done["resumed_from_step"]["0"]) > 0
    else:  # the checkpoint died with the node: the job started again
        assert done["attempts"] == 1 and "resumed_from_step" not in done
    clean = tmp_path / "clean"
    assert main(["sweep", str(path), "--out", str(clean), "--workers", "1", "--quiet"]) == 0
    assert (out / "summary.json").read_bytes() == (clean / "summary.json").read_bytes()
    print(
        f"node killed, storage={storage}: {json.dumps(done.get('resumed_from_step'))}, attempts {done['attempts']}"
    )
