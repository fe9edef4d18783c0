"""Deep Safe OC on Four Rooms through the CLI: each trial's final options evaluated exactly on the tabular model,
test episodes on the option model, Fig. 2 / Fig. 5 / termination maps; other envs get none of it."""

import json

import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra; without it these tests are skipped, not broken

from safevar import exact  # noqa: E402 - after the importorskip
from safevar.cli import main  # noqa: E402
from safevar.config import config_from_dict  # noqa: E402
from safevar.deep.normalise import RunningMeanStd  # noqa: E402
from safevar.deep.safe_oc import (  # noqa: E402
    CHECKPOINT_NAME,
    Config,
    Networks,
    load_checkpoint,
    policy_from_checkpoint,
    tabular_options,
    train_batch,
)
from safevar.envs.four_rooms import FourRoomsEnv, build_model, hallway_states, observations_of_states  # noqa: E402
from safevar.report import _run_section  # noqa: E402
from safevar.runs.deep_oc_four_rooms import checkpoint_arrays, four_rooms_env  # noqa: E402
from safevar.tabular import option_model  # noqa: E402
from safevar.tabular.option_model import termination_flow  # noqa: E402
from safevar.tabular.rollouts import sample_option_rollouts  # noqa: E402

pytestmark = pytest.mark.deep

TINY = [
    "--options", "2", "--total-steps", "256", "--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2",
    "--update-epochs", "1", "--tensorboard", "false", "--workers", "1", "--max-episode-steps", "60",
]  # fmt: skip
MAPS = ("fig2_visitation.png", "fig5_trajectories.png")

CORRIDOR = """
wwwwwwww
wS  f Gw
wwwwwwww
"""


class Shifted(gym.ObservationWrapper):
    """Four Rooms one-hot vectors rolled by one: the same space, but not the observations of the model's states."""

    def observation(self, observation):
        return np.roll(observation, 1)


class OneHot(gym.ObservationWrapper):
    """The index env seen as one-hot vectors by a wrapper (the tabular state is the argmax)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (env.observation_space.n,), np.float32)

    def observation(self, observation):
        return np.eye(self.observation_space.shape[0], dtype=np.float32)[observation]


for _id, _entry, _kwargs in (
    (
        "safevar-test/MapsCorridor-v0",
        "safevar.envs.four_rooms:FourRoomsEnv",
        {"layout": CORRIDOR, "obs_mode": "onehot"},
    ),
    ("safevar-test/MapsShifted-v0", lambda: Shifted(FourRoomsEnv(obs_mode="onehot")), {}),
    ("safevar-test/MapsWrappedOneHot-v0", lambda: OneHot(FourRoomsEnv()), {}),
):
    if _id not in gym.registry:
        gym.register(_id, entry_point=_entry, kwargs=_kwargs, max_episode_steps=77)


def test_four_rooms_envs_are_recognised_by_their_unwrapped_class_and_observations():
    onehot, pixels = (
        four_rooms_env("safevar/FourRoomsOneHot-v0"),
        four_rooms_env("safevar/FourRoomsPixels-v0"),
    )
    assert (onehot.obs_mode, onehot.max_steps, onehot.model.n_states) == ("onehot", 500, 104)
    assert (pixels.obs_mode, pixels.max_steps) == ("pixels", 500)
    assert four_rooms_env("safevar/FourRoomsOneHot-v0", max_episode_steps=60).max_steps == 60
    corridor = four_rooms_env("safevar-test/MapsCorridor-v0")  # a user's registration with its own map
    assert corridor.model.n_states == 6 and np.array_equal(corridor.model.P, build_model(CORRIDOR).P)
    assert corridor.max_steps == 77
    assert four_rooms_env("safevar-test/MapsWrappedOneHot-v0").obs_mode == "onehot"
    # integer observations (the deep agent refuses them), changed observations, other envs, unknown ids: None
    for env_id in (
        "safevar/FourRooms-v0",
        "safevar-test/MapsShifted-v0",
        "CartPole-v1",
        "safevar-test/Nope-v0",
    ):
        assert four_rooms_env(env_id) is None, env_id


def expected_visits(model, pi, beta, mu):
    """Expected visits per state of an episode of the options, by a linear solve on the chain over (s, w)."""
    S, W, _ = pi.shape
    P = np.zeros((S, W, S, W))  # (s, w) -> (s', w'): act, move, then terminate and redraw in a live s'
    for s in np.flatnonzero(~model.terminal):
        for w in range(W):
            nxt = np.einsum("a,ay->y", pi[s, w], model.P[s])
            stay = np.where(model.terminal, 0.0, 1.0 - beta[:, w])
            redraw = np.where(model.terminal, 0.0, beta[:, w])
            P[s, w, :, w] += nxt * stay
            P[s, w] += (nxt * redraw)[:, None] * mu
    P = P.reshape(S * W, S * W)
    start = (model.start[:, None] * mu).reshape(-1)
    n = np.linalg.solve((np.eye(S * W) - P).T, start)
    return n.reshape(S, W).sum(axis=1)


def recompute(path, model):
    """A trial's exact figures from its checkpoint alone: networks, observation statistics, tables, solves."""
    ckpt = load_checkpoint(path / CHECKPOINT_NAME)
    config = config_from_dict(Config, ckpt["config"])
    nets = Networks(config, [0], (model.n_states,), gym.spaces.Discrete(4))
    nets.load_trial_state(0, ckpt["networks"])
    rms = RunningMeanStd(1, (model.n_states,))
    rms.load_trial_state(0, ckpt["obs_rms"])
    t = tabular_options(nets, np.eye(model.n_states), rms, config.clip_obs)
    pi, beta, mu = t["intra_policy"], t["termination"], t["option_policy"]
    start = exact.start_return(
        option_model.option_model(model, beta, mu), option_model.flat_policy(pi), config.gamma
    )
    visits = expected_visits(model, pi, beta, mu)
    return start.mean, start.std, visits[model.frozen].sum() / visits.sum(), t, config


def test_cli_on_four_rooms_writes_the_maps_and_the_exact_figures(tmp_path, capsys):
    out = tmp_path / "rooms"
    argv = [
        "train",
        "deep-safe-oc",
        "--env",
        "safevar/FourRoomsOneHot-v0",
        "--psi",
        "0",
        "0.5",
        "--trials",
        "2",
    ]
    flags = [
        "--reward-scale",
        "0.02",
        "--norm-reward",
        "false",
        "--total-steps",
        "128",
    ]  # one iteration a trial
    assert main([*argv, "--out", str(out), *TINY, *flags]) == 0
    assert "frozen (exact)" in capsys.readouterr().out
    for name in (*MAPS, "terminations_psi0.png", "terminations_psi0p5.png", "option_usage.png"):
        assert (out / name).stat().st_size > 5000, name
    summary = json.loads((out / "summary.json").read_text())
    model = FourRoomsEnv().model
    for row, folder in zip(summary["psi"], ("psi-0", "psi-0.5"), strict=True):
        assert (
            len(row["exact_start_return_std_per_trial"]) == len(row["frozen_visit_fraction_per_trial"]) == 2
        )
        for k in range(2):
            mean, std, frozen, tables, config = recompute(out / folder / f"trial-{k}", model)
            assert row["exact_start_return_mean_per_trial"][k] == pytest.approx(mean, abs=1e-12)
            assert row["exact_start_return_std_per_trial"][k] == pytest.approx(std, abs=1e-12)
            assert row["exact_frozen_visit_fraction_per_trial"][k] == pytest.approx(frozen, abs=1e-12)
            # the test episodes are the tabular sampler's on these tables, seeded with the trial's seed
            rollouts = sample_option_rollouts(
                model, tables["intra_policy"][None], tables["termination"][None], tables["option_policy"][None],
                100, seed=config.seed, gamma=config.gamma, max_steps=60,
            )  # fmt: skip
            assert row["frozen_visit_fraction_per_trial"][k] == rollouts.frozen_visit_fraction[0]
            # where the options end: the exact flow of these tables near the paper's hallways
            arrivals, ends = termination_flow(
                model, tables["intra_policy"], tables["termination"], tables["option_policy"]
            )
            near = hallway_states(radius=1)
            np.testing.assert_allclose(
                row["hallway_termination_share_per_trial"][k], ends[near].sum(0) / ends.sum(0), rtol=1e-12
            )
            assert row["hallway_arrival_share_pooled_per_trial"][k] == pytest.approx(
                arrivals[near].sum() / arrivals.sum(), rel=1e-12
            )
            beta = tables["termination"]  # the termination map: mean beta near the hallways over elsewhere
            far = np.setdiff1d(np.arange(beta.shape[0]), near)
            np.testing.assert_allclose(
                row["hallway_beta_ratio_per_trial"][k], beta[near].mean(0) / beta[far].mean(0), rtol=1e-12
            )
        assert row["exact_start_return_std"] == pytest.approx(
            np.mean(row["exact_start_return_std_per_trial"])
        )
        assert 0 < row["exact_frozen_visit_fraction"] < 1 and row["test_episodes"] == 100

    section = _run_section(out)  # what safevar report reads: the test returns fill its risk table
    point, data = section.points[1]
    assert section.algorithm == "deep-safe-oc" and point.config.psi == 0.5
    assert data.rollouts.shape == (2, 100)
    assert np.array_equal(data.per_trial["exact frozen-visit fraction"],
                          summary["psi"][1]["exact_frozen_visit_fraction_per_trial"])  # fmt: skip
    arrays = section.points[0][0].arrays[0]
    assert arrays["test_trajectory_states"].shape == (2, 61) and arrays["termination"].shape == (2, 104, 2)
    assert arrays["test_trajectory_states"][0, 0] == 0  # Fig. 5's trajectory starts in the top-left corner


def test_pixel_agents_are_evaluated_as_tables_of_their_cnn(tmp_path):
    rooms = four_rooms_env("safevar/FourRoomsPixels-v0", max_episode_steps=60)
    config = Config(env="safevar/FourRoomsPixels-v0", options=2, total_steps=128, num_envs=2, num_steps=64,
                    num_minibatches=2, update_epochs=1, max_episode_steps=60, psi=0.5, tensorboard=False)  # fmt: skip
    train_batch([config], run_dirs=[tmp_path / "trial-0"])
    arrays = checkpoint_arrays([tmp_path / "trial-0"], rooms, [config])
    _, nets, rms, _ = policy_from_checkpoint(load_checkpoint(tmp_path / "trial-0" / CHECKPOINT_NAME))
    assert rms is None  # the minatar torso reads raw pixels
    images = observations_of_states(rooms.model, "pixels")
    t = tabular_options(nets, images)
    pi, beta, mu = t["intra_policy"], t["termination"], t["option_policy"]
    start = exact.start_return(
        option_model.option_model(rooms.model, beta, mu), option_model.flat_policy(pi), 0.99
    )
    visits = expected_visits(rooms.model, pi, beta, mu)
    assert arrays["exact_mean"][0] == pytest.approx(start.mean, abs=1e-12)
    assert arrays["exact_std"][0] == pytest.approx(start.std, abs=1e-12)
    assert arrays["exact_frozen_fraction"][0] == pytest.approx(
        visits[rooms.model.frozen].sum() / visits.sum()
    )
    assert arrays["test_discounted_returns"].shape == (1, 100) and np.array_equal(
        arrays["termination"][0], beta
    )


def test_other_envs_get_no_maps_and_no_exact_figures(tmp_path):
    out = tmp_path / "cartpole"
    assert (
        main(["train", "deep-safe-oc", "--env", "CartPole-v1", "--psi", "0", "--out", str(out), *TINY]) == 0
    )
    summary = json.loads((out / "summary.json").read_text())
    assert "exact" not in summary and not any(k.startswith("exact") for k in summary["psi"][0])
    assert (
        (out / "score.png").is_file() and not any(out.glob("fig*.png")) and not any(out.glob("terminations*"))
    )
    _, data = _run_section(out).points[0]
    assert data.rollouts is None and not data.per_trial
