"""The paper's Four Rooms domain: map facts, hand-checked transitions, the Gymnasium contract, bad layouts."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safevar  # noqa: F401  (registers safevar/FourRooms-v0)
from safevar.envs import ENV_ID, FOUR_ROOMS_FROZEN, FourRoomsEnv, build_model, parse_layout

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
MOVES = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}

# The map exactly as docs/background.md draws it (the goal cell is a blank there: row 7, col 9).
PAPER_MAP = [
    "wwwwwwwwwwwww",
    "w     w     w",
    "w   ffwff   w",
    "w  fffffff  w",
    "w   ffwff   w",
    "w     w     w",
    "ww wwww     w",
    "w     www www",
    "w     w     w",
    "w     w     w",
    "w           w",
    "w     w     w",
    "wwwwwwwwwwwww",
]


def with_char(layout: str, row: int, col: int, char: str) -> str:
    rows = [list(r) for r in layout.split("\n")]
    rows[row][col] = char
    return "\n".join("".join(r) for r in rows)


def state_of(model, row: int, col: int) -> int:
    matches = np.flatnonzero((model.cells[:, 0] == row) & (model.cells[:, 1] == col))
    assert len(matches) == 1, f"({row}, {col}) is not a free cell"
    return int(matches[0])


@pytest.fixture(scope="module")
def model():
    return build_model()


# -- the paper's map -----------------------------------------------------------------------------------------


def test_default_layout_is_the_paper_map_with_the_goal_in_the_east_hallway():
    rows = FOUR_ROOMS_FROZEN.split("\n")
    assert len(rows) == 13
    for i, (ours, paper) in enumerate(zip(rows, PAPER_MAP, strict=True)):
        expected = paper if i != 7 else paper[:9] + "G" + paper[10:]
        assert ours == expected, f"row {i}"


def test_map_facts(model):
    assert model.n_states == 104
    assert model.n_actions == 4
    assert model.grid_shape == (13, 13)
    # Free cells are numbered row-major.
    free = [(i, j) for i, row in enumerate(PAPER_MAP) for j, ch in enumerate(row) if ch != "w"]
    assert len(free) == 104
    np.testing.assert_array_equal(model.cells, np.array(free))
    np.testing.assert_array_equal(model.walls, np.array([[ch == "w" for ch in row] for row in PAPER_MAP]))
    assert tuple(model.cells[25]) == (3, 6)  # the top hallway
    assert tuple(model.cells[62]) == (7, 9)  # the goal, the east hallway
    frozen_cells = {(i, j) for i, row in enumerate(PAPER_MAP) for j, ch in enumerate(row) if ch == "f"}
    assert len(frozen_cells) == 15
    assert {tuple(c) for c in model.cells[model.frozen]} == frozen_cells
    assert model.frozen[25]  # the diamond surrounds (and includes) the top hallway
    np.testing.assert_array_equal(np.flatnonzero(model.terminal), [62])


def test_start_is_uniform_over_the_103_other_cells_frozen_included(model):
    assert model.start[62] == 0.0
    others = np.arange(104) != 62
    np.testing.assert_allclose(model.start[others], 1.0 / 103, rtol=0, atol=1e-15)
    assert model.start[model.frozen].min() > 0


def test_reset_draws_every_start_cell_uniformly():
    env = FourRoomsEnv()
    counts = np.zeros(104)
    env.reset(seed=0)
    for _ in range(20600):
        s, info = env.reset()
        counts[s] += 1
        assert info["prob"] == pytest.approx(1 / 103)
    assert counts[62] == 0
    expected = 20600 / 103  # 200 each; binomial sd ~14
    assert np.all(np.abs(counts[np.arange(104) != 62] - expected) < 5 * np.sqrt(expected))


# -- hand-checked transitions --------------------------------------------------------------------------------


def row_of(model, s: int, a: int) -> dict[tuple[int, int], float]:
    """The P row of (s, a) as {(row, col) of s': probability}, zeros dropped."""
    return {
        tuple(int(x) for x in model.cells[t]): float(model.P[s, a, t]) for t in np.flatnonzero(model.P[s, a])
    }


def assert_row(model, cell, action, expected):
    got = row_of(model, state_of(model, *cell), action)
    assert got.keys() == expected.keys(), (cell, action, got)
    for target, p in expected.items():
        assert got[target] == pytest.approx(p, abs=1e-12), (cell, action, target, got)


@pytest.mark.parametrize(
    ("mode", "cell", "action", "expected"),
    [
        # Corner (1, 1): up and left are walls.
        ("action", (1, 1), UP, {(1, 1): 0.8 + 0.2 / 3, (2, 1): 0.2 / 3, (1, 2): 0.2 / 3}),
        ("action", (1, 1), RIGHT, {(1, 2): 0.8, (1, 1): 2 * 0.2 / 3, (2, 1): 0.2 / 3}),
        ("neighbour", (1, 1), UP, {(1, 1): 0.8, (2, 1): 0.1, (1, 2): 0.1}),
        ("neighbour", (1, 1), RIGHT, {(1, 2): 0.9, (2, 1): 0.1}),
        # Top hallway (3, 6), state 25: only left and right are open.
        ("action", (3, 6), RIGHT, {(3, 7): 0.8, (3, 6): 2 * 0.2 / 3, (3, 5): 0.2 / 3}),
        ("action", (3, 6), UP, {(3, 6): 0.8 + 0.2 / 3, (3, 5): 0.2 / 3, (3, 7): 0.2 / 3}),
        ("neighbour", (3, 6), RIGHT, {(3, 7): 0.9, (3, 5): 0.1}),
        ("neighbour", (3, 6), DOWN, {(3, 6): 0.8, (3, 5): 0.1, (3, 7): 0.1}),
        # (2, 5), frozen, a wall on its right only.
        ("action", (2, 5), UP, {(1, 5): 0.8, (3, 5): 0.2 / 3, (2, 4): 0.2 / 3, (2, 5): 0.2 / 3}),
        ("neighbour", (2, 5), UP, {(1, 5): 0.8 + 0.2 / 3, (3, 5): 0.2 / 3, (2, 4): 0.2 / 3}),
        ("neighbour", (2, 5), RIGHT, {(2, 5): 0.8, (1, 5): 0.2 / 3, (3, 5): 0.2 / 3, (2, 4): 0.2 / 3}),
        # (6, 9), above the goal: down enters it.
        ("action", (6, 9), DOWN, {(7, 9): 0.8, (5, 9): 0.2 / 3, (6, 8): 0.2 / 3, (6, 10): 0.2 / 3}),
        ("neighbour", (6, 9), DOWN, {(7, 9): 0.85, (5, 9): 0.05, (6, 8): 0.05, (6, 10): 0.05}),
    ],
)
def test_hand_checked_rows(mode, cell, action, expected):
    assert_row(build_model(slip_mode=mode), cell, action, expected)


def reference_P(rows: list[str], slip: float, mode: str) -> np.ndarray:
    """Plain-python transition table straight from the map text."""
    free = [(i, j) for i, row in enumerate(rows) for j, ch in enumerate(row) if ch not in "w#"]
    index = {c: k for k, c in enumerate(free)}
    goal = next(k for k, (i, j) in enumerate(free) if rows[i][j] == "G")
    P = np.zeros((len(free), 4, len(free)))

    def dest(c, a):
        nxt = (c[0] + MOVES[a][0], c[1] + MOVES[a][1])
        return index.get(nxt, index[c])

    for k, c in enumerate(free):
        if k == goal:
            P[k, :, k] = 1.0
            continue
        for a in range(4):
            P[k, a, dest(c, a)] += 1 - slip
            if mode == "action":
                for b in range(4):
                    if b != a:
                        P[k, a, dest(c, b)] += slip / 3
            else:
                neighbours = [dest(c, b) for b in range(4) if dest(c, b) != k]
                for t in neighbours:
                    P[k, a, t] += slip / len(neighbours)
    return P


@pytest.mark.parametrize("mode", ["action", "neighbour"])
@pytest.mark.parametrize("slip", [0.0, 0.2, 0.5, 1.0])
def test_whole_table_matches_a_reference_built_from_the_map_text(mode, slip):
    m = build_model(slip=slip, slip_mode=mode)
    np.testing.assert_allclose(m.P, reference_P(FOUR_ROOMS_FROZEN.split("\n"), slip, mode), atol=1e-12)
    np.testing.assert_allclose(m.P.sum(axis=2), 1.0, atol=1e-12)


def test_slip_zero_is_deterministic_and_walls_block(model):
    m = build_model(slip=0.0)
    s = state_of(m, 1, 1)
    assert m.P[s, UP, s] == 1.0 and m.P[s, LEFT, s] == 1.0
    assert m.P[s, RIGHT, state_of(m, 1, 2)] == 1.0
    assert m.P[s, DOWN, state_of(m, 2, 1)] == 1.0


def test_rewards_frozen_noise_and_goal(model):
    support = model.P > 0
    frozen_rows = model.frozen[:, None, None] & support
    # Variance 64 exactly on every transition that starts in a frozen cell (none of them can enter the goal).
    assert not support[model.frozen][:, :, 62].any()
    assert np.all(model.reward_var[frozen_rows] == 64.0)
    assert np.all(model.reward_var[~model.frozen] == 0.0)
    # Mean 0 everywhere but on entering the goal, which pays 50.
    into_goal = support.copy()
    into_goal[:, :, np.arange(104) != 62] = False
    into_goal[62] = False
    assert into_goal.sum() > 0
    assert np.all(model.reward_mean[into_goal] == 50.0)
    live_not_goal = support.copy()
    live_not_goal[:, :, 62] = False
    assert np.all(model.reward_mean[live_not_goal] == 0.0)
    np.testing.assert_allclose(model.expected_reward()[state_of(model, 6, 9), DOWN], 0.8 * 50)


def test_custom_std_and_goal_reward():
    m = build_model(frozen_std=3.0, goal_reward=7.0)
    assert np.all(m.reward_var[25][m.P[25] > 0] == 9.0)
    assert m.reward_mean[state_of(m, 8, 9), UP, 62] == 7.0


def test_sparse_model_reconstructs_the_dense_one(model):
    sp = model.sparse()
    S, A, _ = model.P.shape
    for s in range(S):
        for a in range(A):
            probs = np.diff(np.concatenate([[0.0], sp.cum_prob[s, a]]))
            dense = np.zeros(S)
            np.add.at(dense, sp.next_state[s, a], probs)
            np.testing.assert_allclose(dense, model.P[s, a], atol=1e-12)
            used = probs > 0
            np.testing.assert_array_equal(
                sp.reward_mean[s, a, used], model.reward_mean[s, a, sp.next_state[s, a, used]]
            )
            np.testing.assert_array_equal(
                sp.reward_std[s, a, used] ** 2, model.reward_var[s, a, sp.next_state[s, a, used]]
            )
    assert sp.start_cum[-1] == 1.0
    np.testing.assert_allclose(np.diff(np.concatenate([[0.0], sp.start_cum])), model.start, atol=1e-12)


# -- the Gymnasium contract ----------------------------------------------------------------------------------


def test_goal_pays_50_and_terminates():
    env = gym.make(ENV_ID, layout=with_char(FOUR_ROOMS_FROZEN, 6, 9, "S"), slip=0.0)
    s, _ = env.reset(seed=0)
    assert tuple(env.unwrapped.model.cells[s]) == (6, 9)
    s, reward, terminated, truncated, info = env.step(DOWN)
    assert s == 62
    assert reward == 50.0
    assert terminated is True and truncated is False
    assert info == {"prob": 1.0, "frozen": False}


def test_frozen_noise_through_step():
    # Start at (1, 5), step down onto the frozen (2, 5), then push into the wall on its right forever.
    env = gym.make(ENV_ID, layout=with_char(FOUR_ROOMS_FROZEN, 1, 5, "S"), slip=0.0)
    rewards = []
    seed = 3
    while len(rewards) < 4000:
        env.reset(seed=seed)
        seed = None
        s, reward, _, _, info = env.step(DOWN)
        assert tuple(env.unwrapped.model.cells[s]) == (2, 5)
        assert reward == 0.0 and info == {"prob": 1.0, "frozen": False}
        truncated = False
        while not truncated:
            s2, reward, terminated, truncated, info = env.step(RIGHT)
            assert s2 == s and not terminated and info == {"prob": 1.0, "frozen": True}
            rewards.append(reward)
    rewards = np.array(rewards)
    assert abs(rewards.mean()) < 4 * 8 / np.sqrt(len(rewards))
    assert rewards.std() == pytest.approx(8.0, rel=0.05)


def test_time_limit_is_a_truncation_at_500_steps():
    env = gym.make(ENV_ID, layout=with_char(FOUR_ROOMS_FROZEN, 1, 1, "S"), slip=0.0)
    assert env.spec.max_episode_steps == 500
    env.reset(seed=0)
    for t in range(1, 501):
        s, reward, terminated, truncated, _ = env.step(UP)  # the corner: pushing into the wall forever
        assert s == 0 and reward == 0.0 and not terminated
        assert truncated == (t == 500), t


def test_max_episode_steps_keyword():
    env = gym.make(ENV_ID, layout=with_char(FOUR_ROOMS_FROZEN, 1, 1, "S"), slip=0.0, max_episode_steps=7)
    env.reset(seed=0)
    flags = [env.step(LEFT)[3] for _ in range(7)]
    assert flags == [False] * 6 + [True]


@pytest.mark.parametrize("render_mode", [None, "ansi", "rgb_array"])
@pytest.mark.parametrize("slip_mode", ["action", "neighbour"])
def test_check_env_passes_without_warnings(render_mode, slip_mode):
    env = gym.make(ENV_ID, render_mode=render_mode, slip_mode=slip_mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def trajectory(env, seed: int, steps: int = 300):
    actions = np.random.default_rng(1234).integers(0, 4, size=steps)
    out = [env.reset(seed=seed)[0]]
    for a in actions:
        s, r, terminated, truncated, _ = env.step(int(a))
        out.append((s, r, terminated, truncated))
        if terminated or truncated:
            out.append(env.reset()[0])
    return out


def test_same_seed_same_trajectory_different_seed_different():
    first = trajectory(gym.make(ENV_ID), seed=7)
    second = trajectory(gym.make(ENV_ID), seed=7)
    assert first == second  # bit-identical rewards included
    other = trajectory(gym.make(ENV_ID), seed=8)
    assert first != other
    # Re-seeding the same env replays it.
    env = gym.make(ENV_ID)
    assert trajectory(env, seed=7) == trajectory(env, seed=7)
    noisy = [step[1] for step in first[1:] if isinstance(step, tuple) and step[1] not in (0.0, 50.0)]
    assert noisy, "the trajectory should cross frozen cells so the noise draws are compared too"


def test_invalid_action_raises():
    env = FourRoomsEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(4)


# -- rendering -----------------------------------------------------------------------------------------------


def test_ansi_render_draws_the_map_and_the_agent():
    env = gym.make(ENV_ID, layout=with_char(FOUR_ROOMS_FROZEN, 1, 1, "S"), slip=0.0, render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    lines = text.rstrip("\n").split("\n")
    assert len(lines) == 13
    assert lines[1][1] == "A"
    assert lines[7][9] == "G"
    assert sum(line.count("f") for line in lines) == 15
    assert lines[0] == "w" * 13
    env.step(RIGHT)
    lines = env.render().rstrip("\n").split("\n")
    assert lines[1][1] == " " and lines[1][2] == "A"
    assert "right" in lines[-1]
    assert text.count("A") == 1


def test_rgb_render_shape_dtype_and_agent():
    env = gym.make(ENV_ID, layout=with_char(FOUR_ROOMS_FROZEN, 1, 1, "S"), slip=0.0, render_mode="rgb_array")
    env.reset(seed=0)
    before = env.render()
    assert before.dtype == np.uint8
    assert before.ndim == 3 and before.shape[2] == 3
    h, w = before.shape[0] // 13, before.shape[1] // 13
    assert before.shape == (13 * h, 13 * w, 3) and h > 1

    def block(image, i, j):
        return image[i * h : (i + 1) * h, j * w : (j + 1) * w]

    # Walls, free, frozen and goal cells are told apart.
    colours = {
        name: tuple(block(before, i, j)[0, 0]) for name, (i, j) in {"wall": (0, 0), "free": (5, 1)}.items()
    }
    colours["frozen"] = tuple(block(before, 3, 6)[0, 0])
    colours["goal"] = tuple(block(before, 7, 9)[0, 0])
    assert len(set(colours.values())) == 4
    assert np.all(block(before, 7, 9) == colours["goal"])
    env.step(RIGHT)
    after = env.render()
    changed = np.argwhere(np.any(before != after, axis=2))
    cells_changed = {(int(y) // h, int(x) // w) for y, x in changed}
    assert cells_changed == {(1, 1), (1, 2)}
    # The agent is drawn in a colour the empty cell it left does not have.
    assert np.all(block(after, 1, 1) == colours["free"])
    assert np.any(np.any(block(after, 1, 2) != np.array(colours["free"]), axis=2))


def test_render_without_mode_warns_and_bad_mode_raises():
    env = FourRoomsEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        FourRoomsEnv(render_mode="human")


# -- malformed layouts and keyword arguments -----------------------------------------------------------------


GOOD = "\n".join(["wwwww", "w  Gw", "w f w", "wwwww"])


def test_a_small_layout_parses():
    parsed = parse_layout(GOOD)
    assert parsed["cells"].tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]]
    assert parsed["goal"] == 2
    assert parsed["frozen"].tolist() == [False, False, False, False, True, False]
    assert parsed["start_cells"].tolist() == [True, True, False, True, True, True]


def test_alternative_characters_and_start_marks():
    alt = "\n".join(["#####", "#S.G#", "#.F.#", "#####"])
    parsed = parse_layout(alt)
    assert parsed["frozen"].tolist() == [False, False, False, False, True, False]
    assert parsed["start_cells"].tolist() == [True, False, False, False, False, False]
    m = build_model(alt)
    assert m.start.tolist() == [1.0, 0, 0, 0, 0, 0]
    # Leading/trailing newlines and Windows line ends are accepted.
    assert parse_layout("\n" + GOOD.replace("\n", "\r\n") + "\n")["goal"] == 2


@pytest.mark.parametrize(
    ("layout", "pattern"),
    [
        ("\n".join(["wwwww", "w   w", "w f w", "wwwww"]), r"no goal"),
        ("\n".join(["wwwww", "wG  w", "w  Gw", "wwwww"]), r"row 2, column 3: a second goal"),
        ("\n".join(["wwwwww", "w wG w", "wwwwww"]), r"row 1, column 1: start cell cannot reach the goal"),
        ("\n".join(["wwwww", "w  Gw", "w f w", "wwww"]), r"row 3 has 4 columns, row 0 has 5"),
        ("\n".join(["wwwww", "w  Gw", "w fxw", "wwwww"]), r"row 2, column 3: unknown character 'x'"),
        ("\n".join(["ww ww", "w  Gw", "w f w", "wwwww"]), r"row 0, column 2: open border"),
        ("\n".join(["wwwww", "w  Gw", "  f w", "wwwww"]), r"row 2, column 0: open border"),
        ("\n".join(["wwwww", "w  G ", "w f w", "wwwww"]), r"row 1, column 4: open border"),
        ("\n".join(["wwwww", "w  Gw", "w f w", "ww ww"]), r"row 3, column 2: open border"),
        ("\n".join(["wwww", "wGww", "wwww"]), r"no start cell"),
        ("", r"empty"),
    ],
)
def test_malformed_layouts_name_the_row_and_column(layout, pattern):
    with pytest.raises(ValueError, match=pattern):
        parse_layout(layout)
    with pytest.raises(ValueError, match=pattern):
        gym.make(ENV_ID, layout=layout)


def test_unreachable_start_cell_in_the_default_map_is_named():
    # Wall off the corner (1, 1) of the default map.
    layout = with_char(with_char(FOUR_ROOMS_FROZEN, 1, 2, "w"), 2, 1, "w")
    with pytest.raises(ValueError, match=r"row 1, column 1: start cell cannot reach the goal"):
        FourRoomsEnv(layout=layout)


def test_a_walled_off_cell_that_is_not_a_start_is_allowed():
    parsed = parse_layout("\n".join(["wwwwww", "w wGSw", "wwwwww"]))
    assert parsed["start_cells"].tolist() == [False, False, True]


def test_layout_must_be_a_string():
    with pytest.raises(ValueError, match="string"):
        parse_layout(["wwww"])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"slip": -0.01}, r"slip must be in \[0, 1\], got -0.01"),
        ({"slip": 1.5}, r"slip must be in \[0, 1\], got 1.5"),
        ({"slip": float("nan")}, r"slip must be in \[0, 1\]"),
        ({"slip_mode": "neighbor"}, r"slip_mode must be one of action, neighbour, got 'neighbor'"),
        ({"frozen_std": -1.0}, r"frozen_std must be non-negative, got -1.0"),
    ],
)
def test_keyword_validation(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        build_model(**kwargs)
    with pytest.raises(ValueError, match=pattern):
        gym.make(ENV_ID, **kwargs)


def test_zero_frozen_std_removes_the_noise():
    m = build_model(frozen_std=0.0)
    assert np.all(m.reward_var == 0.0)
