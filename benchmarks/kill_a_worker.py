"""Kill a sweep's worker mid-job and show that the sweep finishes with every job exactly once.

    python benchmarks/kill_a_worker.py example-safe-ppo /tmp/ppo-kill local
    python benchmarks/kill_a_worker.py example-safe-ppo /tmp/ppo-kill-ray ray   # Ray in a loopback-only namespace

Starts ``safevar sweep SWEEP --out OUT --backend BACKEND``, waits until a Safe PPO job has written its first
checkpoint, sends SIGKILL to the pid in that job's ``running.json``, waits for the sweep to end, and prints each
job's ``done.json`` (attempts, pid, the step a retry resumed from) and any partial file left. The Ray backend runs
inside ``unshare --net`` with only the loopback interface up (Ray binds every interface), which needs root.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

LOOPBACK_ONLY = ["unshare", "--net", "--", "sh", "-c", 'ip link set lo up && exec "$@"', "sh"]


def main(sweep: str, out: Path, backend: str) -> int:
    prefix = LOOPBACK_ONLY if backend == "ray" else []
    argv = [*prefix, sys.executable, "-m", "safevar.cli", "sweep", sweep, "--out", str(out), "--backend", backend,
            "--quiet"]  # fmt: skip
    start = time.monotonic()
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    while killed is None and process.poll() is None:
        for running in out.glob("jobs/*/*/trial-*/running.json"):
            if not (running.parent / "checkpoint.pt").is_file():
                continue
            try:
                info = json.loads(running.read_text())
            except (ValueError, FileNotFoundError):  # the job finished in between
                continue
            os.kill(info["pid"], signal.SIGKILL)
            killed = (str(running.parent.relative_to(out)), info["pid"], round(time.monotonic() - start, 1))
            break
        time.sleep(0.05)
    _, err = process.communicate()
    print(
        f"killed: {killed[0]} (pid {killed[1]}) {killed[2]} s after the start" if killed else "killed: none"
    )
    print(f"exit status {process.returncode}, {time.monotonic() - start:.1f} s wall")
    print("stderr:", err.strip())
    dones = sorted(out.glob("jobs/**/done.json"))
    print(f"done.json files: {len(dones)}")
    for done in dones:
        record = json.loads(done.read_text())
        print(f"  {done.parent.relative_to(out)}: attempts {record['attempts']}, pid {record['pid']}, "
              f"resumed from step {record.get('resumed_from_step')}")  # fmt: skip
    for metrics in sorted(out.glob("jobs/**/metrics.csv")):
        print(
            f"  {metrics.parent.relative_to(out)}: {len(metrics.read_text().splitlines()) - 1} iterations logged"
        )
    partial = [p for p in out.rglob("*") if p.name.endswith(".tmp") or ".partial-" in p.name]
    print(f"partial files: {partial}")
    return process.returncode


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[3] not in ("local", "ray"):
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], Path(sys.argv[2]), sys.argv[3]))
