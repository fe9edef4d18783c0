"""One registry that every command reads: a new agent is one runner module and one registry line.

The toy agents here are variants of Safe AC and Safe PPO under names of their own, each one small runner module
(a family entry) registered by one line: an entry point of a distribution that exists only in this test's folder.
Nothing else in safevar knows them, and ``train``, ``sweep`` (whose jobs run in spawned worker processes, which find
the registration themselves), ``evaluate``, ``report`` and ``status`` all work for them. Commands dispatch on what a
run directory or checkpoint records, never on which reader does not raise.
"""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from safevar.cli import main
from safevar.runs import algorithms

TOY_AC = '''
"""A toy tabular agent: Safe AC under another name, with Safe AC's presets."""
import dataclasses

from safevar.runs import safe_ac_run

FAMILY = dataclasses.replace(safe_ac_run.FAMILY, name="toy-ac", title="Toy AC", presets="safe-ac")
ALGORITHM = FAMILY.algorithm()
add_arguments, run = FAMILY.add_arguments, FAMILY.run
'''

TOY_PPO = '''
"""A toy deep agent: Safe PPO under another name."""
import dataclasses

from safevar.runs import safe_ppo_run

FAMILY = dataclasses.replace(safe_ppo_run.FAMILY, name="toy-ppo", title="Toy PPO")
ALGORITHM = FAMILY.algorithm()
add_arguments, run = FAMILY.add_arguments, FAMILY.run
'''


@pytest.fixture
def toy_registry(tmp_path, monkeypatch):
    """The toy agents' modules and their one registry line each (an entry point), on sys.path."""
    plugins = tmp_path / "plugins"
    dist = plugins / "safevar_toys-0.dist-info"
    dist.mkdir(parents=True)
    (plugins / "toy_ac.py").write_text(textwrap.dedent(TOY_AC))
    (plugins / "toy_ppo.py").write_text(textwrap.dedent(TOY_PPO))
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: safevar-toys\nVersion: 0\n")
    (dist / "entry_points.txt").write_text("[safevar.algorithms]\ntoy-ac = toy_ac\ntoy-ppo = toy_ppo\n")
    monkeypatch.syspath_prepend(str(plugins))  # spawned sweep workers inherit sys.path
    for name, entry in algorithms.plugins().items():  # the registry as a fresh process builds it
        monkeypatch.setitem(algorithms.REGISTRY, name, entry)
    return plugins


def test_plugins_find_the_toys_and_never_replace_a_builtin(toy_registry, tmp_path):
    found = algorithms.plugins()
    assert {"toy-ac", "toy-ppo"} <= set(found) and found["toy-ac"].module == "toy_ac"
    dist = toy_registry / "safevar_toys-0.dist-info"
    (dist / "entry_points.txt").write_text("[safevar.algorithms]\nsafe-ac = toy_ac\n")
    assert "safe-ac" not in algorithms.plugins()


def test_a_registered_toy_tabular_agent_runs_through_every_command(toy_registry, tmp_path, capsys):
    pytest.importorskip("rliable")  # safevar report needs the stats extra
    run = tmp_path / "toy"
    args = ["--psi", "0", "0.1", "--trials", "2", "--episodes", "5", "--quiet"]
    assert main(["train", "toy-ac", *args, "--out", str(run)]) == 0
    assert json.loads((run / "config.json").read_text())["algorithm"] == "toy-ac"
    assert json.loads((run / "summary.json").read_text())["algorithm"] == "toy-ac"
    # the variant is Safe AC: the same config and seed give the same arrays
    assert main(["train", "safe-ac", *args, "--out", str(tmp_path / "ac")]) == 0
    toy, ac = np.load(run / "returns.npz"), np.load(tmp_path / "ac" / "returns.npz")
    assert toy.files == ac.files and all(np.array_equal(toy[k], ac[k]) for k in ac.files)

    sweep_file = tmp_path / "toy.toml"
    sweep_file.write_text(
        'name = "toys"\n[[experiment]]\nalgorithm = "toy-ac"\n[experiment.config]\ntrials = 2\nepisodes = 5\n'
        "[experiment.grid]\npsi = [0.0, 0.1]\n"
    )
    sweep_out = tmp_path / "sweep"
    assert main(["sweep", str(sweep_file), "--out", str(sweep_out), "--workers", "1", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["status", str(sweep_out)]) == 0
    assert "2 done" in capsys.readouterr().out
    assert main(["report", str(run), str(sweep_out), "--out", str(tmp_path / "report"), "--reps", "100"]) == 0
    report = (tmp_path / "report" / "report.md").read_text()
    assert "toy-ac" in report


@pytest.mark.deep
def test_a_registered_toy_deep_agent_runs_through_every_command(toy_registry, tmp_path, capsys):
    pytest.importorskip("torch")
    pytest.importorskip("rliable")
    run = tmp_path / "toy"
    flags = ["--env", "Pendulum-v1", "--total-steps", "512", "--num-envs", "2", "--num-steps", "128",
             "--tensorboard", "false", "--workers", "1"]  # fmt: skip
    assert main(["train", "toy-ppo", "--psi", "0", "0.1", *flags, "--out", str(run)]) == 0
    assert json.loads((run / "sweep.json").read_text())["algorithm"] == "toy-ppo"
    capsys.readouterr()
    assert main(["status", str(run)]) == 0
    assert "2 done" in capsys.readouterr().out
    assert main(["evaluate", str(run), "--episodes", "2", "--quiet"]) == 0
    assert len(json.loads((run / "evaluation.json").read_text())["trials"]) == 2
    assert main(["report", str(run), "--out", str(tmp_path / "report"), "--reps", "100"]) == 0
    assert "toy-ppo" in (tmp_path / "report" / "report.md").read_text()
    # a Safe PPO command refuses the toy's run directory by its record, not by a reader failing
    assert main(["train", "safe-ppo", "--resume", "--out", str(run)]) == 2
    assert "toy-ppo" in capsys.readouterr().err


def test_report_dispatches_on_the_recorded_algorithm(tmp_path, capsys):
    pytest.importorskip("rliable")
    run = tmp_path / "run"
    assert main(["train", "safe-ac", "--trials", "2", "--episodes", "5", "--quiet", "--out", str(run)]) == 0
    record = json.loads((run / "config.json").read_text())
    record["algorithm"] = "no-such-agent"
    (run / "config.json").write_text(json.dumps(record))
    capsys.readouterr()
    assert main(["report", str(run), "--out", str(tmp_path / "report")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no-such-agent" in err and "Traceback" not in err


def test_checkpoint_formats_are_the_agents_own():
    pytest.importorskip("torch")
    from safevar.deep import safe_oc, safe_ppo

    assert algorithms.get("safe-ppo").checkpoint_format == safe_ppo.CHECKPOINT_FORMAT
    assert algorithms.get("deep-safe-oc").checkpoint_format == safe_oc.CHECKPOINT_FORMAT
    assert algorithms.by_checkpoint_format(safe_oc.CHECKPOINT_FORMAT).name == "deep-safe-oc"
    assert algorithms.by_checkpoint_format("no such format") is None


def test_train_commands_come_from_the_registry(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for name, entry in algorithms.REGISTRY.items():
        assert name in out and entry.summary.split(",")[0] in " ".join(out.split())
