"""Steps per second of safevar's Safe PPO on HalfCheetah against the environment's own ceiling (and CleanRL).

    .venv/bin/python benchmarks/bench_ppo.py --trials 20                 # ceiling, K = 1, K = 20, profile
    .venv/bin/python benchmarks/bench_ppo.py --trials 20 --cleanrl /tmp/cleanrl_ppo_continuous_action.py \\
        --cleanrl-python /tmp/cleanrl-venv/bin/python                    # and CleanRL, in its own environment

Every measurement runs in a fresh process (so its peak RSS is its own), one after the other, interleaved
``--repeats`` times (ceiling, ours, ceiling, ours, ...), so that a shared machine's drift hits all of them alike:

* **ceiling**: the same vector layout (one Gymnasium ``SyncVectorEnv`` of ``trials x num_envs`` HalfCheetah-v5 envs,
  same wrappers, same-step autoreset), stepped with uniformly random actions and no learning, for the same number of
  steps; the rate ours could reach if learning cost nothing.
* **ours**: ``train_batch`` of ``trials`` configs (the default config, psi alternating 0 and 0.15, seeds 1, 2, ...;
  one group, and for K > 1 also two pipelined groups),
  rate = steps summed over the trials / wall-clock time of the training loop (CleanRL's ``SPS`` definition: env
  creation and imports excluded, rollout and update included).
* **CleanRL** (optional): its ``ppo_continuous_action.py`` with its defaults on HalfCheetah-v4, its last ``SPS``.

``--profile`` times one more batch, unpipelined (``groups=1``, so that the parts add up to the whole), with its parts
measured separately: env stepping (inside ``envs.step``), the policy at rollout time (inference), learning (the
critics over the rollout, GAE and the PPO epochs), and the rest (bookkeeping: rollout buffers, normalisers, episode
counters, metrics).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import time

import numpy as np


def base_config(steps_per_trial: int, **changes):
    from safevar.deep.safe_ppo import Config

    return dataclasses.replace(
        Config(env="HalfCheetah-v5", total_steps=steps_per_trial, tensorboard=False), **changes
    )


def trial_configs(trials: int, steps_per_trial: int, **changes) -> list:
    base = base_config(steps_per_trial, **changes)
    return [dataclasses.replace(base, psi=0.15 * (k % 2), seed=1 + k) for k in range(trials)]


def measure_ours(trials: int, steps_per_trial: int, threads: int, groups: int | None = None) -> dict:
    from safevar.deep.safe_ppo import train_batch

    configs = trial_configs(trials, steps_per_trial, torch_threads=threads)
    cpu = cpu_seconds()
    results = train_batch(configs, groups=groups)
    cpu = cpu_seconds() - cpu
    loop_seconds = max(float(np.sum(configs[0].batch_size / r.metrics["steps_per_second"])) for r in results)
    steps = sum(int(r.metrics["global_step"][-1]) for r in results)
    return {"rate": steps / loop_seconds, "seconds": loop_seconds, "steps": steps, "cpu_rate": steps / cpu}


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)  # every thread of this process
    return usage.ru_utime + usage.ru_stime


def measure_ceiling(trials: int, steps_per_trial: int) -> dict:
    from safevar.deep.safe_ppo import make_vector_env

    config = base_config(steps_per_trial)
    envs = make_vector_env(config, trials * config.num_envs)
    rng = np.random.default_rng(0)
    low, high = envs.single_action_space.low, envs.single_action_space.high
    steps = config.num_iterations * config.num_steps
    actions = rng.uniform(low, high, (64, envs.num_envs, low.size))
    envs.reset(seed=list(range(envs.num_envs)))
    start, cpu = time.perf_counter(), cpu_seconds()
    for t in range(steps):
        envs.step(actions[t % 64])
    seconds, cpu = time.perf_counter() - start, cpu_seconds() - cpu
    envs.close()
    total = steps * envs.num_envs
    return {"rate": total / seconds, "seconds": seconds, "steps": total, "cpu_rate": total / cpu}


def measure_profile(trials: int, steps_per_trial: int, threads: int) -> dict:
    """One batch with its parts timed: env stepping, update, inference at rollout time, the rest."""
    import gymnasium as gym
    import torch

    from safevar.deep import safe_ppo

    spent = {"env": 0.0, "update": 0.0, "inference": 0.0}
    depth = {"update": 0}

    def timed(key, fn):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[key] += time.perf_counter() - start

        return wrapper

    def update(*args, **kwargs):
        depth["update"] += 1
        try:
            return original_update(*args, **kwargs)
        finally:
            depth["update"] -= 1

    original_update = safe_ppo._learn
    safe_ppo._learn = timed("update", update)
    gym.vector.SyncVectorEnv.step = timed("env", gym.vector.SyncVectorEnv.step)
    forward = torch.nn.Sequential.forward

    def inference(self, *args, **kwargs):
        if depth["update"]:
            return forward(self, *args, **kwargs)
        return timed("inference", forward)(self, *args, **kwargs)

    torch.nn.Sequential.forward = inference
    total = measure_ours(trials, steps_per_trial, threads, groups=1)  # no pipeline: the parts add up
    spent["bookkeeping"] = total["seconds"] - sum(spent.values())
    return {**total, "parts": spent}


def cleanrl(script: str, python: str, total_steps: int) -> float:
    command = [
        python,
        script,
        "--env-id",
        "HalfCheetah-v4",
        "--total-timesteps",
        str(total_steps),
        "--no-cuda",
    ]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    output = subprocess.run(command, capture_output=True, text=True, env=env, cwd="/tmp", check=True).stdout
    rates = re.findall(r"SPS: (\d+)", output)
    if not rates:
        raise RuntimeError(f"no SPS line in CleanRL's output:\n{output[-2000:]}")
    return float(rates[-1])  # cumulative over the whole loop


def child(kind: str, trials: int, steps: int, threads: int, groups: int | None = None) -> dict:
    """Run one measurement in a fresh process; its result and its peak RSS."""
    command = [sys.executable, __file__, "--child", kind, "--trials", str(trials), "--steps", str(steps)]
    command += ["--threads", str(threads)]
    if groups is not None:
        command += ["--groups", str(groups)]
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    out = subprocess.run(command, capture_output=True, text=True, env=env, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=20, help="trials in the batch (default 20)")
    parser.add_argument(
        "--steps", type=int, default=4096, help="env steps per trial (default 4096: 2 iterations)"
    )
    parser.add_argument("--repeats", type=int, default=1, help="interleaved repeats of every measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the training process")
    parser.add_argument("--profile", action="store_true", help="also time the parts of one batch")
    parser.add_argument("--groups", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cleanrl", help="path to CleanRL's ppo_continuous_action.py (not shipped here)")
    parser.add_argument("--cleanrl-python", default=sys.executable, help="the Python that has CleanRL's deps")
    parser.add_argument("--cleanrl-steps", type=int, default=40_960, help="CleanRL's --total-timesteps")
    parser.add_argument("--child", choices=("ours", "ceiling", "profile"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        fn = {"ours": measure_ours, "ceiling": measure_ceiling, "profile": measure_profile}[args.child]
        if args.child == "ours":
            out = measure_ours(args.trials, args.steps, args.threads, args.groups)
        else:
            out = fn(args.trials, args.steps, *(() if args.child == "ceiling" else (args.threads,)))
        out["rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(out))
        return 0

    runs: dict[str, list[dict]] = {}
    k = args.trials
    plan = [("ceiling K=1", "ceiling", 1, None), ("ours K=1", "ours", 1, None)]
    plan += [(f"ceiling K={k}", "ceiling", k, None), (f"ours K={k}", "ours", k, 1)]
    plan += [(f"ours K={k}, 2 groups", "ours", k, 2)]
    start = time.perf_counter()
    for _ in range(args.repeats):
        for label, kind, trials, groups in plan:
            runs.setdefault(label, []).append(child(kind, trials, args.steps, args.threads, groups))
        if args.cleanrl:
            rate = cleanrl(args.cleanrl, args.cleanrl_python, args.cleanrl_steps)
            runs.setdefault("CleanRL", []).append(
                {"rate": rate, "rss_mb": float("nan"), "cpu_rate": float("nan")}
            )
    elapsed = time.perf_counter() - start

    rate = {label: statistics.median(r["rate"] for r in rs) for label, rs in runs.items()}
    cpu_rate = {label: statistics.median(r["cpu_rate"] for r in rs) for label, rs in runs.items()}
    cleanrl_rate = rate.get("CleanRL", 1217.0)
    source = "measured" if "CleanRL" in rate else "recorded earlier on this machine, not re-run"
    print(
        f"HalfCheetah-v5, {args.steps} steps per trial, {args.threads} torch thread(s), {os.cpu_count()} cores, "
        f"load {os.getloadavg()[0]:.1f}, median of {args.repeats}, {elapsed:.0f} s; CleanRL {cleanrl_rate:.0f} "
        f"steps/s ({source})"
    )
    print(
        f"| {'measurement':<20} | {'steps/s':>8} | {'of ceiling':>10} | {'vs CleanRL':>10} | "
        f"{'steps/CPU-s':>11} | {'of ceiling':>10} | {'peak RSS MB':>11} |"
    )
    print(f"|{'-' * 22}|{'-' * 10}|{'-' * 12}|{'-' * 12}|{'-' * 13}|{'-' * 12}|{'-' * 13}|")
    for label, rs in runs.items():
        trials = label.split("K=")[-1].split(",")[0] if "K=" in label else None
        ceiling = f"ceiling K={trials}" if trials else None
        ours = ceiling is not None and label.startswith("ours")
        share = f"{rate[label] / rate[ceiling]:.0%}" if ours else "-"
        cpu_share = f"{cpu_rate[label] / cpu_rate[ceiling]:.0%}" if ours else "-"
        rss = max(r["rss_mb"] for r in rs)
        print(
            f"| {label:<20} | {rate[label]:>8.0f} | {share:>10} | {rate[label] / cleanrl_rate:>9.2f}x | "
            f"{cpu_rate[label]:>11.0f} | {cpu_share:>10} | {rss:>11.0f} |"
        )
    if args.profile:
        prof = child("profile", args.trials, args.steps, args.threads)
        parts = prof["parts"]
        print(f"\nprofile, K={args.trials}: {prof['rate']:.0f} steps/s, loop {prof['seconds']:.1f} s")
        for name in ("env", "inference", "update", "bookkeeping"):
            print(
                f"  {name.replace('update', 'learn'):<12} {parts[name]:7.2f} s  {parts[name] / prof['seconds']:6.1%}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
