"""The frontier fields of summary.json and frontier.png of the tabular runners."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safevar import cli, exact
from safevar.analysis.frontier_plots import frontier_axes
from safevar.envs import build_model
from safevar.runs.frontier_report import frontier_fields

TINY = "\n".join(["wwwww", "w fGw", "w w w", "w   w", "wwwww"])


def test_fields_are_the_mean_gap_to_the_staircase():
    model = build_model(TINY)
    front = exact.frontier(model, 0.99)
    stds = [front.envelope_std[0], front.envelope_std[-1] + 5.0]
    means = [front.envelope_mean[0] - 1.0, front.envelope_mean[-1] - 3.0]
    fields = frontier_fields(front, means, stds)
    assert fields["frontier_distance"] == pytest.approx(2.0)
    assert fields["frontier_mean_at_std"] == pytest.approx(exact.frontier_mean_at(front, np.mean(stds)))


def test_plot_has_a_title_labels_and_a_legend():
    front = exact.frontier(build_model(TINY), 0.99)
    ax = frontier_axes(front, {"psi=0": [(40.0, 6.0), (41.0, 7.0)], "psi=0.1": [(42.0, 5.0)]})
    assert ax.get_title() and ax.get_xlabel().startswith("std") and ax.get_ylabel().startswith("mean")
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "psi=0.1: final policies" in labels and any("frontier" in x for x in labels)


@pytest.mark.parametrize("algorithm", ["safe-ac", "safe-oc"])
def test_runs_write_the_frontier(tmp_path, algorithm):
    layout = tmp_path / "tiny.txt"
    layout.write_text(TINY)
    out = tmp_path / "run"
    rc = cli.main(["train", algorithm, "--psi", "0", "0.1", "--trials", "3", "--episodes", "30", "--layout",
                   str(layout), "--test-episodes", "2", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    assert (out / "frontier.png").is_file()
    front = exact.frontier(build_model(TINY), 0.99)
    for run in json.loads((out / "summary.json").read_text())["runs"]:
        means, stds = run["exact_start_return_mean_per_trial"], run["exact_start_return_std_per_trial"]
        assert len(means) == len(stds) == 3
        gaps = [exact.frontier_distance(front, m, s) for m, s in zip(means, stds, strict=True)]
        assert run["frontier_distance"] == pytest.approx(np.mean(gaps))
        assert run["frontier_distance"] > -1e-9  # no learned policy beats the frontier here


def test_no_frontier_with_gamma_one(tmp_path):
    from safevar.runs.frontier_report import add_frontier

    runs = [{"exact_start_return_mean_per_trial": [1.0], "exact_start_return_std_per_trial": [0.5]}]
    add_frontier(tmp_path, build_model(TINY), [1.0], runs, ["psi=0"])
    assert runs[0]["frontier_distance"] is None and not (tmp_path / "frontier.png").exists()


def test_runs_of_different_discounts_are_each_held_to_their_own_frontier(tmp_path):
    from safevar.runs.frontier_report import add_frontier

    model = build_model(TINY)
    fronts = {g: exact.frontier(model, g) for g in (0.9, 0.99)}
    runs = [
        {"exact_start_return_mean_per_trial": [fronts[g].envelope_mean[-1] - 1.0],
         "exact_start_return_std_per_trial": [fronts[g].envelope_std[-1]]}
        for g in (0.9, 0.99)
    ]  # fmt: skip
    add_frontier(tmp_path, model, [0.9, 0.99], runs, ["gamma=0.9", "gamma=0.99"])
    assert [r["frontier_distance"] for r in runs] == pytest.approx([1.0, 1.0])
    assert not (tmp_path / "frontier.png").exists()  # one figure holds one frontier
