"""safevar report on sweep, train and reproduce directories, and on runs of one trial."""

from __future__ import annotations

import numpy as np
import pytest

from safevar import report, sweep
from safevar.cli import main
from safevar.envs.model import make_model
from safevar.runs.algorithms import get
from safevar.tabular import safe_oc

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
"""


def same_points(a: report.Section, b: report.Section) -> None:
    assert [p.values for p, _ in a.points] == [p.values for p, _ in b.points]
    for (pa, da), (pb, db) in zip(a.points, b.points, strict=True):
        assert pa.config == pb.config
        for field in ("curves", "final", "x", "spread", "rollouts"):
            np.testing.assert_array_equal(getattr(da, field), getattr(db, field), err_msg=field)


def test_a_train_directory_reports_the_numbers_of_the_same_sweep(tmp_path, capsys):
    pytest.importorskip("rliable")  # safevar report needs the stats extra
    (experiment,) = sweep.parse(TABULAR).experiments
    swept = tmp_path / "swept"  # the sweep's experiment, in this process, its job files kept
    sweep.run_here(experiment, swept, swept / "jobs", progress=False)
    jobs = sweep.plan(experiment, swept, state_root=swept / "jobs")
    algorithm = get("safe-ac")
    points = [(p, algorithm.report(p)) for p in sweep.collect(experiment, jobs)]
    from_jobs = report.Section(swept, "ac", "safe-ac", experiment.env, points)
    trained = tmp_path / "trained"
    argv = [
        "train",
        "safe-ac",
        "--psi",
        "0",
        "0.1",
        "--trials",
        "3",
        "--episodes",
        "20",
        "--test-episodes",
        "5",
    ]
    assert main([*argv, "--out", str(trained), "--quiet"]) == 0
    (from_train,) = report.load_experiments(trained)
    (from_folder,) = report.load_experiments(swept)  # a sweep's experiment folder is a run directory too
    assert from_train.algorithm == "safe-ac" and from_train.name == "trained"
    assert from_jobs.points[0][1].rollouts is not None
    same_points(from_jobs, from_train)  # the rollouts drawn again are the run's own, bit for bit
    same_points(from_jobs, from_folder)
    capsys.readouterr()
    assert main(["report", str(trained), "--reps", "200"]) == 0
    text = (trained / "report.md").read_text()
    assert "## trained: safe-ac on safevar/FourRooms-v0" in text and "psi = 0.1 " in text and "p = " in text
    assert text.count("n/a") == 1  # (the header's) three trials and test rollouts: every figure is there
    assert (trained / "report" / "00-trained-curves.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_safe_oc_run_gets_its_own_test_rollouts_back(tmp_path):
    out = tmp_path / "oc"
    argv = [
        "train",
        "safe-oc",
        "--psi",
        "0",
        "0.01",
        "--trials",
        "2",
        "--episodes",
        "15",
        "--test-episodes",
        "4",
    ]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    (section,) = report.load_experiments(out)
    model = make_model(safe_oc.DEFAULT_ENV)
    for point, data in section.points:
        result = safe_oc.train(point.config, model)
        expected = safe_oc.sample_rollouts(result, 4)
        np.testing.assert_array_equal(data.curves, result.discounted_returns)
        np.testing.assert_array_equal(data.rollouts, expected.discounted_returns)


@pytest.mark.slow
def test_one_trial_reports_na_and_reproduce_all_and_safe_ppo_directories_are_read(tmp_path, capsys):
    pytest.importorskip("torch")  # trains Safe PPO: the deep extra
    pytest.importorskip("rliable")  # safevar report needs the stats extra
    parent = tmp_path / "reproduce"  # the layout of `safevar reproduce all`: DIR/fig1, DIR/oc
    ac = [
        "train",
        "safe-ac",
        "--psi",
        "0",
        "0.1",
        "--trials",
        "1",
        "--episodes",
        "20",
        "--test-episodes",
        "5",
    ]
    assert main([*ac, "--out", str(parent / "fig1"), "--quiet"]) == 0
    oc = [
        "train",
        "safe-oc",
        "--psi",
        "0",
        "0.01",
        "--trials",
        "2",
        "--episodes",
        "15",
        "--test-episodes",
        "4",
    ]
    assert main([*oc, "--out", str(parent / "oc"), "--quiet"]) == 0
    ppo = tmp_path / "ppo"
    argv = ["train", "safe-ppo", "--env", "Pendulum-v1", "--psi", "0", "0.15", "--total-steps", "256",
            "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "4", "--update-epochs", "1",
            "--max-episode-steps", "50", "--tensorboard", "false", "--workers", "1", "--out", str(ppo)]  # fmt: skip
    assert main(argv) == 0  # one trial per psi, the default
    capsys.readouterr()
    out = tmp_path / "report"
    assert main(["report", str(parent), str(ppo), "--out", str(out), "--reps", "200"]) == 0
    text = (out / "report.md").read_text()
    for heading in ("## fig1: safe-ac on", "## oc: safe-oc on", "## ppo: safe-ppo on Pendulum-v1"):
        assert heading in text, text
    fig1 = text[text.index("## fig1") : text.index("## oc")]
    assert "| psi = 0 | 1 |" in fig1 and "| n/a (one trial) |" in fig1  # no across-trial std of one trial
    assert "psi = 0.1 against psi = 0: n/a (one trial)" in fig1
    ppo_part = text[text.index("## ppo") :]
    assert "| psi = 0.15 | 1 |" in ppo_part and "n/a (one trial)" in ppo_part
    oc_part = text[text.index("## oc") : text.index("## ppo")]
    assert "n/a (one trial)" not in oc_part and "Brown-Forsythe" in oc_part  # two trials: the statistics
    pngs = sorted(p.name for p in (out / "report").glob("*.png"))
    assert len(pngs) == 10 and "00-fig1-intervals.png" in pngs and "02-ppo-curves.png" in pngs
    assert "tradeoff.png" in pngs  # oc's two trials have test rollouts


def test_a_directory_that_holds_no_run_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a sweep, train or reproduce directory" in err, err
    broken = tmp_path / "broken"  # a train directory whose config.json lost its fields
    broken.mkdir()
    (broken / "config.json").write_text('{"algorithm": "safe-ac"}', encoding="utf-8")
    np.savez(broken / "returns.npz", psi=np.zeros(1))
    assert main(["report", str(broken)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not the config of a safe-ac run" in err, err
    assert sorted(p.name for p in broken.iterdir()) == ["config.json", "returns.npz"]  # nothing written


def test_the_risk_table_and_the_trade_off_figure_hold_the_rollouts_statistics(tmp_path, capsys):
    """Where final policies have test rollouts: a risk table whose figures are stats.risk_return's, and a
    trade-off figure; --mv-lambda adds J, a negative one is a one-line error."""
    pytest.importorskip("rliable")  # safevar report needs the stats extra
    (experiment,) = sweep.parse(TABULAR).experiments
    out = tmp_path / "swept"
    sweep.run_here(experiment, out, out / "jobs", progress=False)
    (section,) = report.load_experiments(out)
    capsys.readouterr()
    assert main(["report", str(out), "--reps", "200", "--mv-lambda", "0.01"]) == 0
    text = (out / "report.md").read_text()
    assert "Risk and return of the final policies (5 test episodes per trial" in text
    assert "J = mean - 0.01 var" in text and "## Risk against return" in text
    assert (out / "report" / "tradeoff.png").stat().st_size > 1000
    point, data = section.points[1]
    expected = report.stats.risk_return(data.rollouts, 0.01, reps=200)
    row = next(line for line in text.splitlines() if line.startswith(f"| {report.label(point.values)} | 3 |")
               and "J" not in line and line.count("[") >= 6)  # fmt: skip
    assert expected.mean.text(1) in row and expected.mean_variance.text(1) in row
    assert expected.sharpe.text(2) in row
    assert main(["report", str(out), "--mv-lambda", "-1"]) == 2
    assert "--mv-lambda must be >= 0" in capsys.readouterr().err


def test_label_offsets_move_overlapping_labels_apart():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safevar.report import label_offsets

    fig, ax = plt.subplots()
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 100)
    labels = [("lambda=1", 50.0, 50.0), ("lambda=2", 50.5, 50.2), ("far away", 5.0, 90.0)]
    offsets = label_offsets(ax, labels, fontsize=7)
    plt.close(fig)
    assert offsets[0] == 4.0 and offsets[2] == 4.0  # nothing to avoid
    assert offsets[1] <= 4.0 - 1.3 * 7  # moved down at least one line below the first


def test_tradeoff_joins_points_along_psi_one_line_per_other_value():
    """A two-factor grid (psi x lr_sigma) is joined along psi with lr_sigma fixed, in psi's order, not in grid
    order (which zig-zags across lr_sigma and reads like a frontier)."""
    from safevar.report import tradeoff_lines
    from safevar.runs.algorithms import Point

    grid = [{"psi": psi, "lr_sigma": lr} for lr in (0.01, 0.02) for psi in (0.1, 0.0, 0.05)]
    points = [Point(i, None, values, []) for i, values in enumerate(grid)]
    lines = tradeoff_lines(points)
    assert [fixed for fixed, _ in lines] == ["lr_sigma = 0.01", "lr_sigma = 0.02"]
    for fixed, members in lines:
        assert [p.values["psi"] for p in members] == [0.0, 0.05, 0.1]
        assert {p.values["lr_sigma"] for p in members} == {float(fixed.split("= ")[1])}
    # only psi varies: one line, in psi's order; only mv_lambda varies (MVPI): joined along it
    single = tradeoff_lines([Point(i, None, {"psi": psi}, []) for i, psi in enumerate((0.2, 0.0, 0.1))])
    assert len(single) == 1 and [p.values["psi"] for p in single[0][1]] == [0.0, 0.1, 0.2]
    mvpi = tradeoff_lines([Point(i, None, {"mv_lambda": m}, []) for i, m in enumerate((1.0, 0.1))])
    assert [p.values["mv_lambda"] for p in mvpi[0][1]] == [0.1, 1.0]


def test_the_baseline_is_where_every_risk_knob_of_the_algorithm_is_zero():
    """report compares a point with the one whose risk knobs (psi; Safe PPO's MVPI adds mv_lambda) are all 0 and
    whose other grid values are the same: an MVPI grid over mv_lambda finds its plain-PPO point."""
    import types

    from safevar.report import _baseline, _knobs_zero
    from safevar.runs.algorithms import Point, get

    knobs = get("safe-ppo").risk_knobs
    assert knobs == ("psi", "mv_lambda") and get("safe-ac").risk_knobs == ("psi",)

    def point(i: int, **values: float) -> tuple:
        config = types.SimpleNamespace(psi=values.get("psi", 0.0), mv_lambda=values.get("mv_lambda", 0.0))
        return Point(i, config, values, []), f"data{i}"

    points = [
        point(0, mv_lambda=0.0, lr=1.0),
        point(1, mv_lambda=0.5, lr=1.0),
        point(2, mv_lambda=0.0, lr=2.0),
    ]
    assert _baseline(points, points[1][0].values, knobs)[0].index == 0
    assert not _knobs_zero(points[1][0].config, knobs) and _knobs_zero(points[2][0].config, knobs)
    # with psi as the only knob (the old rule) the MVPI point would have been taken for a baseline
    assert _knobs_zero(points[1][0].config, ("psi",))
