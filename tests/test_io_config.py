"""Atomic result files, the config-to-CLI helper, and the splitmix64 streams of the tabular kernels."""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Optional  # noqa: UP035  (both spellings of an optional field are supported)

import numpy as np
import pytest

from safevar.config import (
    add_config_arguments,
    arg,
    check,
    config_from_args,
    config_from_dict,
    config_to_dict,
    flag_name,
    psi_text,
)
from safevar.io import atomic_open, read_json, write_csv, write_json, write_npz
from safevar.runs.psi_runs import psi_folder, read_table
from safevar.tabular.sampling import normal, trial_seeds, uniform

# -- atomic writes -------------------------------------------------------------------------------------------


class Boom(RuntimeError):
    pass


def test_a_failing_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    path = tmp_path / "result.json"
    write_json(path, {"old": 1})
    with pytest.raises(Boom):
        with atomic_open(path) as handle:
            handle.write('{"new": ')
            handle.flush()
            raise Boom
    assert read_json(path) == {"old": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_a_failing_first_write_leaves_nothing(tmp_path):
    path = tmp_path / "sub" / "fresh.bin"
    with pytest.raises(KeyboardInterrupt):
        with atomic_open(path, "wb") as handle:
            handle.write(b"partial")
            raise KeyboardInterrupt
    assert not path.exists()
    assert list(path.parent.iterdir()) == []


def test_a_failing_serialisation_keeps_the_old_json(tmp_path):
    path = tmp_path / "r.json"
    write_json(path, [1, 2, 3])
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json(path, {"bad": object()})
    assert read_json(path) == [1, 2, 3]
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_a_successful_write_replaces_the_file(tmp_path):
    path = tmp_path / "r.json"
    write_json(path, {"a": 1})
    out = write_json(path, {"a": np.float64(2.5), "b": np.arange(3), "c": tmp_path, "d": np.int32(4)})
    assert out == path
    assert read_json(path) == {"a": 2.5, "b": [0, 1, 2], "c": str(tmp_path), "d": 4}
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_read_json_on_a_corrupt_file(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"a": 1,\n "b": ', encoding="utf-8")
    with pytest.raises(ValueError, match=r"broken.json is not valid JSON: .* at line 2"):
        read_json(path)


def test_npz_and_csv(tmp_path):
    write_npz(tmp_path / "a.npz", x=np.arange(4.0), y=np.eye(2))
    with np.load(tmp_path / "a.npz") as data:
        np.testing.assert_array_equal(data["x"], np.arange(4.0))
        np.testing.assert_array_equal(data["y"], np.eye(2))
    write_csv(tmp_path / "t.csv", ["a", "b"], [(1, 2.5), ("x", "y")])
    assert (tmp_path / "t.csv").read_text(encoding="utf-8").splitlines() == ["a,b", "1,2.5", "x,y"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "t.csv"]


# -- the config helper ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TinyConfig:
    trials: int = arg(50, "independent trials")
    lr_theta: float = arg(0.001, "policy step size")
    use_traces: bool = arg(True, "accumulate eligibility traces")
    env_id: str = arg("safevar/FourRooms-v0", "environment id")
    psis: tuple[float, ...] = arg((0.0, 0.05), "variance penalties")
    seeds: tuple[int, ...] = arg(lambda: (1, 2), "seeds (a factory default)")
    budget: int | None = arg(None, "optional step budget")
    label: Optional[str] = arg(None, "optional label")  # noqa: UP045

    def __post_init__(self):
        check(self.trials > 0, f"trials must be positive, got {self.trials}")

    @property
    def n_runs(self) -> int:
        return self.trials * len(self.psis)


def parser_for(cls=TinyConfig, **kwargs):
    parser = argparse.ArgumentParser(prog="tiny", exit_on_error=False)
    add_config_arguments(parser, cls, **kwargs)
    return parser


def test_flag_names():
    assert flag_name("lr_theta") == "--lr-theta"


def test_no_flags_give_the_defaults():
    config = config_from_args(TinyConfig, parser_for().parse_args([]))
    assert config == TinyConfig()
    assert config.seeds == (1, 2) and config.budget is None


def test_every_field_type_round_trips_through_the_flags():
    argv = [
        "--trials", "7",
        "--lr-theta", "0.25",
        "--use-traces", "false",
        "--env-id", "FrozenLake-v1",
        "--psis", "0", "0.1", "0.2",
        "--seeds", "5",
        "--budget", "1000",
        "--label", "run a",
    ]  # fmt: skip
    config = config_from_args(TinyConfig, parser_for().parse_args(argv))
    assert config == TinyConfig(7, 0.25, False, "FrozenLake-v1", (0.0, 0.1, 0.2), (5,), 1000, "run a")
    assert type(config.trials) is int and type(config.lr_theta) is float
    assert type(config.psis) is tuple and type(config.seeds[0]) is int
    assert config.n_runs == 21


@pytest.mark.parametrize(
    ("text", "value"), [("true", True), ("YES", True), ("1", True), ("off", False), ("0", False)]
)
def test_bool_spellings(text, value):
    assert config_from_args(TinyConfig, parser_for().parse_args(["--use-traces", text])).use_traces is value


def test_bad_values_are_rejected():
    with pytest.raises(argparse.ArgumentError):
        parser_for().parse_args(["--use-traces", "maybe"])
    with pytest.raises(argparse.ArgumentError):
        parser_for().parse_args(["--trials", "1.5"])
    with pytest.raises(ValueError, match="trials must be positive, got 0"):
        config_from_args(TinyConfig, parser_for().parse_args(["--trials", "0"]))


def test_help_shows_the_help_text_and_default():
    text = parser_for().format_help()
    assert "--lr-theta" in text and "policy step size (default: 0.001)" in text
    assert "(default: [0.0, 0.05])" in text and "(default: null)" in text


def test_exclude_and_overrides():
    parser = parser_for(exclude=["env_id"])
    assert "--env-id" not in parser.format_help()
    config = config_from_args(TinyConfig, parser.parse_args(["--trials", "3"]), env_id="Taxi-v4", trials=4)
    assert config.env_id == "Taxi-v4" and config.trials == 4  # overrides win over flags


def test_dict_round_trip():
    config = TinyConfig(trials=3, psis=(0.1,), budget=10)
    data = config_to_dict(config)
    assert data["psis"] == [0.1] and data["seeds"] == [1, 2]
    assert json.loads(json.dumps(data)) == data
    assert config_from_dict(TinyConfig, json.loads(json.dumps(data))) == config
    assert config_from_dict(TinyConfig, {"trials": 9}) == TinyConfig(trials=9)  # missing keys: defaults


def test_unknown_keys_are_an_error():
    with pytest.raises(ValueError, match="unknown TinyConfig fields: colour, sizes"):
        config_from_dict(TinyConfig, {"trials": 2, "sizes": [1], "colour": "red"})


def test_validation_runs_from_a_dict_too():
    with pytest.raises(ValueError, match="trials must be positive"):
        config_from_dict(TinyConfig, {"trials": -1})


@pytest.mark.parametrize(
    ("psi", "text", "folder"),
    [
        (0.1, "0.1", "psi-0.1"),
        (0, "0", "psi-0"),
        (1e-05, "1e-05", "psi-1e-05"),
        ((0.0, 0.0, 0.1, 0.1), "0,0,0.1,0.1", "psi-0_0_0.1_0.1"),
        ([0.0, 0.5], "0,0.5", "psi-0_0.5"),  # one per option as JSON gives it back
    ],
)
def test_psi_text_and_folder(psi, text, folder):
    assert psi_text(psi) == text
    assert psi_folder(psi) == folder


# -- the splitmix64 streams ----------------------------------------------------------------------------------

MASK = (1 << 64) - 1


def splitmix64(state: int):
    """Reference splitmix64 (Steele, Lea and Flood 2014) in plain Python integers."""
    while True:
        state = (state + 0x9E3779B97F4A7C15) & MASK
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        yield z ^ (z >> 31)


def test_splitmix64_known_values():
    # The first outputs of splitmix64 seeded with 0 (the published reference implementation).
    stream = splitmix64(0)
    assert [next(stream) for _ in range(3)] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]


@pytest.mark.parametrize("seed", [0, 1, 12345, 0xFFFFFFFFFFFFFFFF])
def test_uniform_matches_the_reference(seed):
    rng = np.array([seed], dtype=np.uint64)
    reference = splitmix64(seed)
    for _ in range(200):
        assert uniform(rng, 0) == (next(reference) >> 11) * 2.0**-53
    state = seed
    for _ in range(200):
        state = (state + 0x9E3779B97F4A7C15) & MASK
    assert int(rng[0]) == state  # the stream state advances by the golden gamma per draw


def test_streams_are_independent_per_trial():
    rng = np.array([7, 7, 8], dtype=np.uint64)
    first = [uniform(rng, 0) for _ in range(5)]
    assert int(rng[1]) == 7  # drawing from trial 0 leaves trial 1 alone
    assert [uniform(rng, 1) for _ in range(5)] == first  # same seed, same stream
    assert [uniform(rng, 2) for _ in range(5)] != first


def draws(fn, seed, n):
    rng = np.array([seed], dtype=np.uint64)
    return np.array([fn(rng, 0) for _ in range(n)])


def test_uniform_moments():
    u = draws(uniform, 2024, 100_000)
    assert np.all((u >= 0) & (u < 1))
    assert abs(u.mean() - 0.5) < 4 * np.sqrt(1 / 12 / len(u))
    assert abs(u.var() - 1 / 12) < 4 * np.sqrt(1 / 180 / len(u))  # Var[(U - 1/2)^2] = 1/180
    assert np.histogram(u, bins=10, range=(0, 1))[0].min() > 9_500


def test_normal_moments_and_consumption():
    z = draws(normal, 99, 100_000)
    assert abs(z.mean()) < 4 / np.sqrt(len(z))
    assert abs(z.var() - 1) < 4 * np.sqrt(2 / len(z))
    assert abs(np.mean(z**3)) < 4 * np.sqrt(15 / len(z))
    assert np.mean(np.abs(z) > 1.96) == pytest.approx(0.05, abs=0.004)
    rng = np.array([5], dtype=np.uint64)
    normal(rng, 0)
    assert int(rng[0]) == (5 + 2 * 0x9E3779B97F4A7C15) & MASK  # exactly two uniforms per normal


def test_same_seed_same_stream():
    np.testing.assert_array_equal(draws(normal, 31, 1000), draws(normal, 31, 1000))
    assert not np.array_equal(draws(normal, 31, 1000), draws(normal, 32, 1000))


def test_trial_seeds():
    seeds = trial_seeds(3, 50)
    assert seeds.dtype == np.uint64 and seeds.shape == (50,)
    assert len(set(seeds.tolist())) == 50
    np.testing.assert_array_equal(seeds, trial_seeds(3, 50))
    np.testing.assert_array_equal(
        trial_seeds(3, 10), seeds[:10]
    )  # more trials extend, not reshuffle, the seeds
    assert not np.array_equal(trial_seeds(4, 50), seeds)


def test_a_percent_sign_in_a_help_text_is_shown_not_formatted():
    @dataclasses.dataclass(frozen=True)
    class Percent:
        level: float = arg(0.1, "the worst 10% of the returns")

    parser = argparse.ArgumentParser()
    add_config_arguments(parser, Percent)
    assert "the worst 10% of the returns (default: 0.1)" in " ".join(parser.format_help().split())


def test_read_table_names_the_file_of_an_empty_truncated_or_non_numeric_csv(tmp_path):
    path = write_csv(
        tmp_path / "episodes.csv", ["global_step", "return", "length"], [[96, 0.0, 6], [128, 1.0, 9]]
    )
    header, table = read_table(path)
    assert header == ["global_step", "return", "length"] and table.tolist() == [[96, 0, 6], [128, 1, 9]]
    text = path.read_text()
    cases = {
        "": "is empty",
        text[: text.rindex(",")]: "line 3: 2 values for 3 columns",
        text.replace("128", "x"): "not a table of numbers",
    }
    for content, message in cases.items():
        path.write_text(content)
        with pytest.raises(ValueError, match=message) as info:
            read_table(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)
