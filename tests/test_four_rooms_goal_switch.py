"""benchmarks/four_rooms_goal_switch.py (issue 25's transfer test): Gymnasium's checker, the goal moves at the first
reset after ``switch_after`` steps and nowhere else, a snapshot taken before the switch resumes into the same
episodes, bad arguments are one-line errors."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
import four_rooms_goal_switch as goal_switch  # noqa: E402
from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, FourRoomsEnv  # noqa: E402


def goal_of(env: FourRoomsEnv) -> int:
    return int(np.flatnonzero(env.model.terminal)[0])


def test_passes_gymnasiums_checker():
    check_env(goal_switch.FourRoomsGoalSwitch(switch_after=5), skip_render_check=True)


def test_the_goal_moves_at_the_first_reset_after_switch_after_steps():
    env = goal_switch.FourRoomsGoalSwitch(switch_after=7)
    before, after = (goal_of(m) for m in env.maps)
    assert before == 62 and goal_of(FourRoomsEnv(layout=FOUR_ROOMS_FROZEN)) == 62
    assert tuple(env.maps[1].model.cells[after]) == goal_switch.MOVED_GOALS["far"]  # the -v0 default
    near = goal_switch.FourRoomsGoalSwitch(moved_goal="near").maps[1]
    assert tuple(near.model.cells[goal_of(near)]) == goal_switch.MOVED_GOALS["near"]
    env.reset(seed=0)
    for _ in range(20):  # past switch_after, inside one episode: the goal stays
        *_, info = env.step(0)
        assert not info["goal_switched"] and not env.switched
    _, info = env.reset()
    assert info["goal_switched"] and env.live is env.maps[1]
    assert goal_switch.FourRoomsGoalSwitch(switch_after=0).reset(seed=0)[1]["goal_switched"]


def trajectory(env, steps: int, rng: np.random.Generator) -> list:
    out = []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(4)))
        out.append((int(np.argmax(obs)), reward, terminated, info["goal_switched"]))
        if terminated or truncated:
            env.reset()
    return out


def test_a_snapshot_before_the_switch_resumes_into_the_same_steps():
    from safevar.deep.envs import make_env

    env = make_env("four_rooms_goal_switch:FourRoomsGoalSwitch-v0", env_kwargs={"switch_after": 40})
    env.reset(seed=3)
    trajectory(env, 25, np.random.default_rng(0))
    snap = env.get_snapshot()
    assert snap["kind"] == "env_state"
    first = trajectory(env, 3000, np.random.default_rng(1))
    assert any(s for *_, s in first) and any(t and s for _, _, t, s in first)  # reached the moved goal
    again = make_env("four_rooms_goal_switch:FourRoomsGoalSwitch-v0", env_kwargs={"switch_after": 40})
    again.reset(seed=99)
    assert again.set_snapshot(snap)
    assert trajectory(again, 3000, np.random.default_rng(1)) == first


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"switch_after": -1}, "switch_after must be >= 0"),
        ({"layout": "bridge"}, "takes no layout"),
        ({"obs_mode": "pixels"}, "would show the goal"),
        ({"moved_goal": (0, 0)}, "plain free cell of the map"),
        ({"moved_goal": (40, 2)}, "plain free cell of the map"),
    ],
)
def test_bad_arguments_are_one_line_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        goal_switch.FourRoomsGoalSwitch(**kwargs)
