"""reproduce fig3's analysis: the summary and figures from a results tree of per-trial files, without training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from safevar.analysis import stats
from safevar.cli import main
from safevar.paper import fig3


def write_trial(folder: Path, steps: np.ndarray, score: np.ndarray, returns: np.ndarray, evaluation) -> None:
    folder.mkdir(parents=True)
    lines = ["iteration,global_step,score"] + [
        f"{i},{s},{v}" for i, (s, v) in enumerate(zip(steps, score, strict=True))
    ]
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    rows = ["global_step,return,length"] + [f"{10 * i},{r},1000" for i, r in enumerate(returns)]
    (folder / "episodes.csv").write_text("\n".join(rows) + "\n")
    if evaluation is not None:
        (folder / "evaluation.json").write_text(json.dumps(evaluation))


def results_tree(root: Path, finals: dict[float, np.ndarray], episodes: int = 20) -> Path:
    rng = np.random.default_rng(1)
    steps = np.arange(1, 6) * 1000
    for psi, values in finals.items():
        for k, final in enumerate(values):
            returns = np.full(100, final)  # the final score is the mean of the last 100 training episodes
            score = np.linspace(0, final, steps.size)
            eval_returns = final + rng.normal(0, 10 + 100 * psi, episodes)
            evaluation = {
                "env_id": "HalfCheetah-v5",
                "psi": psi,
                "episodes": episodes,
                "mean": float(eval_returns.mean()),
                "returns": eval_returns.tolist(),
            }
            write_trial(root / f"psi-{psi:g}" / f"trial-{k}", steps, score, returns, evaluation)
    return root


def test_the_summary_holds_the_issues_statistics_and_the_figures_are_drawn(tmp_path):
    pytest.importorskip("scipy")  # the Brown-Forsythe test: the stats extra
    rng = np.random.default_rng(0)
    finals = {0.0: 2000 + rng.normal(0, 1000, 20), 0.15: 2000 + rng.normal(0, 200, 20)}
    root = results_tree(tmp_path / "results" / "halfcheetah", finals)
    summary = fig3.analyse(root, tmp_path / "out", reps=500)
    base, safe = summary["psi"]
    assert [base["psi"], safe["psi"]] == [0.0, 0.15] and base["trials"] == safe["trials"] == 20
    assert base["final_score_mean"] == pytest.approx(finals[0.0].mean())
    assert safe["final_score_std"] == pytest.approx(np.std(finals[0.15], ddof=1))
    low, high = safe["final_score_std_ci95"]
    assert low < safe["final_score_std"] < high
    # a spread five times smaller is detected; the std ratio's interval lies below 1
    test = safe["spread_test"]
    assert test["p_value_one_sided"] < 0.01
    assert test["p_value_one_sided"] == pytest.approx(stats.brown_forsythe(finals[0.0], finals[0.15]).p_less)
    assert test["std_ratio_ci95"][1] < 1 and test["std_ratio"] == pytest.approx(
        np.std(finals[0.15], ddof=1) / np.std(finals[0.0], ddof=1)
    )
    assert "spread_test" not in base
    # within-policy risk from the evaluation returns: psi 0.15's rollouts were drawn with the larger noise
    assert safe["within_policy_std"] > base["within_policy_std"] > 0
    assert safe["cvar_10"] < safe["evaluation_mean"]
    written = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert written == json.loads(json.dumps(summary))
    for name in ("fig3.png", "score.png", "score_std.png"):
        assert (tmp_path / "out" / name).stat().st_size > 5000


def test_no_difference_in_spread_is_not_called_significant(tmp_path):
    pytest.importorskip("scipy")  # the Brown-Forsythe test: the stats extra
    rng = np.random.default_rng(3)
    finals = {0.0: rng.normal(0, 100, 20), 0.1: rng.normal(0, 100, 20)}
    summary = fig3.analyse(results_tree(tmp_path / "r", finals), tmp_path / "out", reps=300)
    test = summary["psi"][1]["spread_test"]
    assert test["p_value_one_sided"] > 0.05 and test["std_ratio_ci95"][0] < 1 < test["std_ratio_ci95"][1]


def test_redraw_from_a_results_tree_through_the_command_line(tmp_path, capsys):
    pytest.importorskip("scipy")  # the Brown-Forsythe test: the stats extra
    rng = np.random.default_rng(0)
    finals = {0.0: rng.normal(2000, 500, 5), 0.05: rng.normal(2000, 300, 5)}
    results_tree(tmp_path / "results" / "humanoid", finals)
    out = tmp_path / "figures"
    assert main(["reproduce", "fig3", "--redraw", str(tmp_path / "results"), "--out", str(out)]) == 0
    assert "humanoid" in capsys.readouterr().out
    assert (out / "humanoid" / "fig3.png").is_file() and (out / "humanoid" / "summary.json").is_file()


def test_bad_fig3_arguments_are_one_line_errors(tmp_path, capsys):
    assert (
        main(["reproduce", "fig3", "--redraw", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    )
    assert "--redraw" in capsys.readouterr().err
    assert main(["reproduce", "fig1", "--scale", "quick", "--out", str(tmp_path / "o")]) == 2
    assert "apply to 'reproduce fig3' only" in capsys.readouterr().err


def test_finished_exports_only_the_batches_that_are_done(tmp_path, capsys, monkeypatch):
    """--finished evaluates and draws the finished jobs of a running reproduction and leaves the others alone."""
    pytest.importorskip("scipy")  # the Brown-Forsythe test: the stats extra
    from safevar import sweep

    out = tmp_path / "fig3"
    jobs = []
    for psi in (0.0, 0.15, 0.1):
        state = f"jobs/halfcheetah/psi{psi:g}/trial-0"
        jobs.append({"experiment": "halfcheetah", "trials": [0, 1], "config": {"psi": psi},
                     "workdir": f"jobs/halfcheetah/psi{psi:g}", "state": state})  # fmt: skip
        for k in (0, 1):
            trial = out / f"jobs/halfcheetah/psi{psi:g}/trial-{k}"
            write_trial(
                trial,
                np.arange(1, 4) * 1000,
                np.linspace(0, 1000 + 90 * k, 3),
                np.full(100, 1000.0 + k),
                None,
            )
        if psi != 0.1:  # psi 0.1 is still training
            (out / state / "done.json").write_text("{}")
    (out / sweep.PLAN_FILE).write_text(json.dumps({"sweep": "reproduce-fig3-full", "jobs": jobs}))

    evaluated = []

    def fake_evaluation(folder, episodes):
        evaluated.append(folder)
        returns = np.linspace(900.0, 1100.0, episodes)
        return {"env_id": "HalfCheetah-v5", "episodes": episodes, "mean": float(returns.mean()),
                "returns": returns.tolist()}  # fmt: skip

    monkeypatch.setattr(fig3, "evaluate_trial", fake_evaluation)
    assert main(["reproduce", "fig3", "--finished", "--out", str(out), "--quiet"]) == 0
    assert sorted(f.parent.name for f in evaluated) == ["psi0", "psi0", "psi0.15", "psi0.15"]
    assert sorted(p.name for p in (out / "results" / "halfcheetah").iterdir()) == ["psi-0", "psi-0.15"]
    summary = json.loads((out / "fig3_summary.json").read_text())
    assert summary["partial"] is True and summary["finished_psi"] == {"halfcheetah": [0.0, 0.15]}
    assert (out / "halfcheetah" / "fig3.png").is_file()
    capsys.readouterr()
    assert main(["reproduce", "fig3", "--finished", "--out", str(tmp_path / "none")]) == 2
    assert "no fig3 reproduction" in capsys.readouterr().err


def test_finished_reads_a_variants_own_sweep_file(tmp_path, monkeypatch):
    """A fig3 variant (the 4M-step sweep, `reproduce-fig3-4m`) is exported from the sweep file it ran with, at the
    full protocol's 100 evaluation episodes."""
    pytest.importorskip("scipy")
    from safevar import sweep

    out = tmp_path / "fig3-4m"
    source = (
        'name = "reproduce-fig3-4m"\n[[experiment]]\nname = "halfcheetah"\nalgorithm = "safe-ppo"\n'
        'env = "HalfCheetah-v5"\ntrials = 2\ntrials_per_job = 1\n[experiment.config]\ntotal_steps = 4_000_000\n'
        "reward_scale = 0.01\nnorm_reward = false\n[experiment.grid]\npsi = [0.0, 0.15]\n"
    )
    out.mkdir()
    (out / "sweep.toml").write_text(source)
    jobs = []
    for psi in (0.0, 0.15):
        for k in (0, 1):
            state = f"jobs/halfcheetah/psi{psi:g}/trial-{k}"
            jobs.append({"experiment": "halfcheetah", "trials": [k], "config": {"psi": psi},
                         "workdir": f"jobs/halfcheetah/psi{psi:g}", "state": state})  # fmt: skip
            write_trial(out / f"jobs/halfcheetah/psi{psi:g}/trial-{k}", np.arange(1, 4) * 1000,
                        np.linspace(0, 1000 + 90 * k, 3), np.full(100, 1000.0 + k), None)  # fmt: skip
            if k == 0:
                (out / state).mkdir(parents=True, exist_ok=True)
                (out / state / "done.json").write_text("{}")
    (out / sweep.PLAN_FILE).write_text(json.dumps({"sweep": "reproduce-fig3-4m", "jobs": jobs}))
    episodes = []

    def fake_evaluation(folder, n):
        episodes.append(n)
        returns = np.linspace(900.0, 1100.0, n)
        return {
            "env_id": "HalfCheetah-v5",
            "episodes": n,
            "mean": float(returns.mean()),
            "returns": returns.tolist(),
        }

    monkeypatch.setattr(fig3, "evaluate_trial", fake_evaluation)
    assert main(["reproduce", "fig3", "--finished", "--out", str(out), "--quiet"]) == 0
    assert episodes == [100, 100]  # the two finished jobs' trials, at the full protocol's episodes
    summary = json.loads((out / "fig3_summary.json").read_text())
    assert summary["finished_psi"] == {"halfcheetah": [0.0, 0.15]} and summary["scale"] == "full"
