"""Named presets of the tabular agents: ``--preset NAME``, explicit flags override it, unknown names are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safevar.cli import main
from safevar.tabular import safe_ac, safe_oc
from safevar.tabular.presets import PRESETS, preset_overrides


@pytest.mark.parametrize(("algorithm", "cls"), [("safe-ac", safe_ac.Config), ("safe-oc", safe_oc.Config)])
def test_every_preset_makes_a_valid_config(algorithm, cls):
    assert PRESETS[algorithm]["paper"] == {}
    assert len(PRESETS[algorithm]) >= 2
    for name in PRESETS[algorithm]:
        cls(**preset_overrides(algorithm, name, cls, {}))


def test_flags_given_override_the_preset():
    name = next(n for n in PRESETS["safe-ac"] if n != "paper")
    values = PRESETS["safe-ac"][name]
    field = next(iter(values))
    assert field not in preset_overrides("safe-ac", name, safe_ac.Config, {field: 123})
    assert preset_overrides("safe-ac", name, safe_ac.Config, {field: None})[field] == values[field]


@pytest.mark.parametrize("algorithm", ["safe-ac", "safe-oc"])
def test_unknown_preset_is_one_line_listing_the_known_ones(tmp_path, capsys, algorithm):
    rc = main(["train", algorithm, "--preset", "fastest", "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert f"unknown preset 'fastest' for {algorithm}; known presets: {', '.join(PRESETS[algorithm])}" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("algorithm", ["safe-ac", "safe-oc"])
def test_the_run_records_the_preset_values_and_the_flags(tmp_path, algorithm):
    name = next(n for n in PRESETS[algorithm] if n != "paper")
    out = tmp_path / "run"
    rc = main(["train", algorithm, "--preset", name, "--psi", "0", "--trials", "2", "--episodes", "7",
               "--layout", "ledge", "--test-episodes", "1", "--out", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    config = json.loads((out / "config.json").read_text())["config"]
    assert config["trials"] == 2 and config["episodes"] == 7
    for field, value in PRESETS[algorithm][name].items():
        if field not in ("trials", "episodes"):
            assert config[field] == (list(value) if isinstance(value, tuple) else value)


@pytest.mark.slow
def test_the_frontier_preset_brings_safe_ac_near_the_frontier():
    """On the bridge map, 10 trials at psi = 0.05: the paper's rates end ~2 below the frontier, the preset < 1."""
    from safevar import exact
    from safevar.envs import build_model

    model = build_model("bridge")
    front = exact.frontier(model, 0.99)

    def distance(**values):
        result = safe_ac.train(safe_ac.Config(psi=0.05, trials=10, **values), model)
        starts = [exact.start_return(model, p, 0.99) for p in result.policy]
        return float(np.mean([exact.frontier_distance(front, s.mean, s.std) for s in starts]))

    preset = preset_overrides("safe-ac", "frontier", safe_ac.Config, {})
    assert distance(**preset) < 1.0 < distance()


@pytest.mark.slow
def test_the_frontier_preset_brings_safe_oc_near_the_frontier(tmp_path):
    """On the bridge map, 10 trials at psi = 0 (temperature 1): the paper's rates end 3.4 below the frontier, the
    preset 0.2."""

    def distance(*flags):
        out = tmp_path / f"run{len(flags)}"
        rc = main(["train", "safe-oc", *flags, "--psi", "0", "--trials", "10", "--layout", "bridge",
                   "--test-episodes", "1", "--out", str(out), "--quiet"])  # fmt: skip
        assert rc == 0
        (run,) = json.loads((out / "summary.json").read_text())["runs"]
        return run["frontier_distance"]

    assert distance("--preset", "frontier") < 1.0 < distance()
