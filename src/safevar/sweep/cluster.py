"""Ray on a real cluster: no shared filesystem assumed, nodes that die, addresses that do not answer.

A Ray task may run on a node that cannot see the driver's ``--out``. The driver writes ``ray.json`` into ``--out``
with a token fresh for each run; a task whose node reads that token there runs its job in place, as on one
machine (the driver's own node, a cluster with a shared filesystem). Any other node runs the job in a folder of its
own, ``$TMPDIR/safevar-ray/<run>/``, laid out as ``--out`` is, and the task returns the job's files, all but its
*resume files* (checkpoints and ``running.json``), through Ray's object store; the driver writes them into
``--out`` atomically: the same bytes as a job run in place.

Resume files stay on the node that wrote them unless ``--storage`` names a place that every node reaches (a shared
path, ``file://``, or an fsspec URL such as ``s3://`` or ``gs://``): a task then copies its job's resume files to
``<storage>/<run>/`` (laid out as ``--out``) as they are written, and every attempt of a job starts from the newest
copy there is: in the storage, on its node, or in the driver's ``--out`` (which ``--resume`` sends with the task).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from safevar.io import read_json, write_bytes, write_json
from safevar.runs.algorithms import JobSpec
from safevar.sweep.jobs import DONE, FAILED, RUNNING, execute, job_folders, one_line

RAY_FILE = "ray.json"  # in --out: the address, the storage and the run's name, and this run's token
SCRATCH = "safevar-ray"  # under $TMPDIR of a node that cannot see --out
SYNC_SECONDS = 0.5  # how often a task copies its job's new resume files to the storage
NO_STORAGE_NOTE = (
    "ran on Ray without --storage: a job checkpoints on its node's own disk, and a retry on another node starts "
    "it again (pass --storage URI, a place every node reaches, to resume it there)"
)
_ADDRESS = re.compile(r"^(?:ray://)?(?P<host>\[[^\]]+\]|[^:/\[\]]+):(?P<port>\d+)$")

# what every task is told: out, token, run, storage (plain data, pickled to the nodes)
Context = dict[str, Any]
Files = dict[str, tuple[int, bytes]]  # path relative to --out -> (mtime in ns, bytes)


def is_resume_file(path: Path) -> bool:
    """A file that only lets a job continue (a checkpoint, the attempt record), not one of its results."""
    from safevar.deep.checkpoint import CHECKPOINT_NAME

    return path.name in (CHECKPOINT_NAME, RUNNING)


def _is_partial(path: Path) -> bool:
    return path.name.startswith(".") and path.name.endswith(".tmp")


def _files(folders: list[Path]) -> list[Path]:
    found = {p for folder in folders if folder.is_dir() for p in folder.rglob("*") if p.is_file()}
    return sorted(p for p in found if not _is_partial(p))


# -------------------------------------------------------------------------------------------------- storage
class PathStorage:
    """A folder that every node mounts at the same path (a plain path or a ``file://`` URL)."""

    def __init__(self, root: str) -> None:
        self.root = Path(root)

    def check(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        probe = write_bytes(self.root / f".probe-{uuid.uuid4().hex}", b"")
        probe.unlink()

    def put(self, rel: str, data: bytes, mtime_ns: int) -> None:
        path = write_bytes(self.root / rel, data)
        os.utime(path, ns=(mtime_ns, mtime_ns))  # its copies compare by the time the job wrote it

    def listing(self, rel: str) -> dict[str, int]:
        base = self.root / rel
        return {p.relative_to(self.root).as_posix(): p.stat().st_mtime_ns for p in _files([base])}

    def get(self, rel: str) -> bytes:
        return (self.root / rel).read_bytes()


class FsspecStorage:
    """An fsspec filesystem (``s3://``, ``gs://``, ...); a copy's time there is the time it was uploaded."""

    def __init__(self, url: str) -> None:
        try:
            import fsspec
        except ModuleNotFoundError:
            raise ValueError(f"--storage {url} needs fsspec: pip install fsspec (and its package for the "
                             "scheme, e.g. s3fs or gcsfs)") from None  # fmt: skip
        try:
            self.fs, self.root = fsspec.core.url_to_fs(url)
        except (ImportError, ValueError) as exc:
            raise ValueError(f"--storage {url}: {one_line(exc)}") from None

    def check(self) -> None:
        probe = f"{self.root}/.probe-{uuid.uuid4().hex}"
        self.fs.pipe_file(probe, b"")
        self.fs.rm_file(probe)

    def put(self, rel: str, data: bytes, mtime_ns: int) -> None:
        self.fs.pipe_file(f"{self.root}/{rel}", data)  # an object store writes a whole object or none

    def listing(self, rel: str) -> dict[str, int]:
        base = f"{self.root}/{rel}"
        if not self.fs.exists(base):
            return {}
        found = {}
        for path in self.fs.find(base):
            name = path.rsplit("/", 1)[-1]
            if not (name.startswith(".") and name.endswith(".tmp")):
                found[path[len(self.root.rstrip("/")) + 1 :]] = int(self.fs.modified(path).timestamp() * 1e9)
        return found

    def get(self, rel: str) -> bytes:
        return self.fs.cat_file(f"{self.root}/{rel}")


Storage = PathStorage | FsspecStorage


def open_storage(url: str) -> Storage:
    """The storage at ``url``: a plain path or ``file://`` is a folder; any other scheme goes through fsspec."""
    scheme = url.split("://", 1)[0] if "://" in url else ""
    if scheme in ("", "file"):
        return PathStorage(url.removeprefix("file://"))
    return FsspecStorage(url)


# ----------------------------------------------------------------------------------------------- the driver
def check_address(address: str, timeout: float) -> None:
    """A one-line ValueError naming ``address`` when nothing answers there within ``timeout`` seconds (Ray itself
    retries for minutes). Addresses without a port (``auto``) are left to Ray."""
    match = _ADDRESS.match(address)
    if match is None:
        return
    host, port = match["host"].strip("[]"), int(match["port"])
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except ConnectionRefusedError:
        raise ValueError(f"nothing listens at the Ray address {address} (connection refused): start the cluster "
                         "with `ray start --head`, or check --address") from None  # fmt: skip
    except TimeoutError:
        raise ValueError(
            f"the Ray address {address} did not answer within {timeout:g} s (--connect-timeout)"
        ) from None
    except OSError as exc:
        raise ValueError(f"cannot reach the Ray address {address}: {one_line(exc)}") from None


def prepare(out: Path, name: str, address: str | None, storage: str | None, resume: bool) -> Context:
    """Write ``ray.json`` into ``out`` (a fresh token; the run's name and, on ``--resume``, its storage kept) and
    return the context every task gets. The storage is checked to be writable here, before any job runs."""
    previous = read_json(out / RAY_FILE) if resume and (out / RAY_FILE).is_file() else {}
    storage = storage if storage is not None else previous.get("storage")
    if storage is not None:
        try:
            open_storage(storage).check()
        except OSError as exc:
            raise ValueError(f"--storage {storage} cannot be written: {one_line(exc)}") from None
    run = previous.get("run") or f"{name}-{uuid.uuid4().hex[:8]}"
    context = {"out": str(out.resolve()), "token": uuid.uuid4().hex, "run": run, "storage": storage}
    write_json(out / RAY_FILE, {"backend": "ray", "address": address or "local", **context})
    return context


def carried_files(job: JobSpec, state: Path) -> Files:
    """The job's resume files in the driver's ``--out`` (left by an earlier run), for a node that cannot see them."""
    out_files: Files = {}
    for path in _files(job_folders(job, state)):
        if is_resume_file(path):
            out_files[str(path)] = (path.stat().st_mtime_ns, path.read_bytes())
    return out_files


def receive(status: dict[str, Any], job: JobSpec, state: Path, out: Path) -> None:
    """Write the files a job returned into ``out`` (atomically, ``done.json`` or ``failed.json`` last), and remove
    what an earlier attempt left in the job's folders there: they then hold what the job wrote, as in place."""
    shipped: dict[str, bytes] = status.pop("files")
    last = {(state / name).relative_to(out).as_posix() for name in (DONE, FAILED)}
    for rel in sorted(shipped, key=lambda r: r in last):
        write_bytes(out / rel, shipped[rel])
    for path in _files(job_folders(job, state)):
        if path.relative_to(out).as_posix() not in shipped:
            path.unlink()


# ------------------------------------------------------------------------------------------------- the node
def sees_driver(out: Path, token: str) -> bool:
    """Whether this node sees the driver's ``--out``: it reads this run's token in its ``ray.json``."""
    try:
        return read_json(out / RAY_FILE).get("token") == token
    except (OSError, ValueError, AttributeError):
        return False


def run_task(job_data: dict[str, Any], state: str, context: Context, carried: Files) -> dict[str, Any]:
    """Run one job on this node (:func:`safevar.sweep.jobs.execute`) and return its status; with
    ``"files"`` (path relative to ``--out`` -> bytes) when this node cannot see ``--out``."""
    out = Path(context["out"])
    shared = sees_driver(out, context["token"])
    root = out if shared else Path(tempfile.gettempdir()) / SCRATCH / context["run"]

    def here(path: str) -> Path:
        return root / os.path.relpath(path, out)

    job = JobSpec.from_dict({**job_data, "workdir": str(here(job_data["workdir"]))})
    state_here = here(state)
    folders = job_folders(job, state_here)
    storage = open_storage(context["storage"]) if context["storage"] else None
    prefix = context["run"]
    offers: dict[str, tuple[int, Callable[[], bytes]]] = {}
    if not shared:
        for path, (mtime, data) in carried.items():
            offers[os.path.relpath(path, out)] = (mtime, lambda data=data: data)
    if storage is not None:
        for folder in folders:
            for rel, mtime in storage.listing(f"{prefix}/{folder.relative_to(root).as_posix()}").items():
                rel = rel.removeprefix(f"{prefix}/")
                if mtime > offers.get(rel, (-1, None))[0]:
                    offers[rel] = (mtime, lambda rel=rel: storage.get(f"{prefix}/{rel}"))
    for rel, (mtime, fetch) in offers.items():  # the newest copy of each resume file
        local = root / rel
        if not local.is_file() or local.stat().st_mtime_ns < mtime:
            write_bytes(local, fetch())
            os.utime(local, ns=(mtime, mtime))
    with _Uploader(storage, prefix, root, folders) if storage is not None else contextlib.nullcontext():
        status = execute(job.to_dict(), str(state_here))
    if not shared:
        status["files"] = {
            p.relative_to(root).as_posix(): p.read_bytes() for p in _files(folders) if not is_resume_file(p)
        }
        for folder in folders:  # the driver has them now; a retry finds the checkpoints in the storage
            shutil.rmtree(folder, ignore_errors=True)
    return status


class _Uploader:
    """Copies the job's new resume files to the storage every :data:`SYNC_SECONDS`, and once more at the end."""

    def __init__(self, storage: Storage, prefix: str, root: Path, folders: list[Path]) -> None:
        self.storage, self.prefix, self.root, self.folders = storage, prefix, root, folders
        self.sent: dict[str, tuple[int, int]] = {}
        self.stop = threading.Event()
        self.warned = False
        self.thread = threading.Thread(target=self._loop, name="safevar-storage", daemon=True)

    def __enter__(self) -> _Uploader:
        for path in _files(self.folders):  # what is already here came from the storage or is older than it
            if is_resume_file(path):
                stat = path.stat()
                self.sent[path.relative_to(self.root).as_posix()] = (stat.st_mtime_ns, stat.st_size)
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self.sync()

    def _loop(self) -> None:
        while not self.stop.wait(SYNC_SECONDS):
            self.sync()

    def sync(self) -> None:
        for path in _files(self.folders):
            if not is_resume_file(path):
                continue
            rel = path.relative_to(self.root).as_posix()
            try:
                # the stat of the very file read: the job may replace it meanwhile
                with open(path, "rb") as handle:
                    stat = os.fstat(handle.fileno())
                    if self.sent.get(rel) == (stat.st_mtime_ns, stat.st_size):
                        continue
                    data = handle.read()
                self.storage.put(f"{self.prefix}/{rel}", data, stat.st_mtime_ns)
                self.sent[rel] = (stat.st_mtime_ns, stat.st_size)
            except FileNotFoundError:
                continue  # running.json, removed as the job ended
            except Exception as exc:  # the storage is down: the job goes on, its retry may start earlier
                if not self.warned:
                    print(f"safevar: cannot copy {rel} to the storage: {one_line(exc)}", file=sys.stderr)
                    self.warned = True
