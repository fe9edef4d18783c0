"""Environments: the paper's Four Rooms with a frozen hallway (index, one-hot or pixel observations), its continuous
version FrozenPointMass, exact tabular models of finite MDPs, and the MinAtar games as Gymnasium environments."""

from safevar.envs.four_rooms import (
    FOUR_ROOMS_FROZEN,
    OBS_MODES,
    FourRoomsEnv,
    build_model,
    observations_of_states,
    parse_layout,
    state_of_observation,
)
from safevar.envs.frozen_point_mass import FrozenPointMassEnv
from safevar.envs.minatar import GAMES as MINATAR_GAMES
from safevar.envs.minatar import MAX_EPISODE_STEPS as MINATAR_MAX_EPISODE_STEPS
from safevar.envs.minatar import MinAtarEnv
from safevar.envs.model import SparseModel, TabularModel, from_toy_text, make_model

ENV_ID = "safevar/FourRooms-v0"
# The same map and time limit seen as one-hot vectors [S] or as images [3, rows, cols] (walls, agent, goal), for deep
# agents given only an id: gymnasium.make(ENV_ID, obs_mode=...) with the mode preset.
OBS_MODE_IDS = {"onehot": "safevar/FourRoomsOneHot-v0", "pixels": "safevar/FourRoomsPixels-v0"}
POINT_MASS_ENV_ID = "safevar/FrozenPointMass-v0"
MINATAR_IDS = {f"safevar/MinAtar-{name}-v1": game for name, game in MINATAR_GAMES.items()}


def register_envs() -> None:
    """Register ``safevar/FourRooms-v0`` (with ``safevar/FourRoomsOneHot-v0`` and ``safevar/FourRoomsPixels-v0``,
    its ``obs_mode`` preset), ``safevar/FrozenPointMass-v0`` and ``safevar/MinAtar-<Game>-v1`` with Gymnasium
    (idempotent; runs on ``import safevar``; the MinAtar ids need the ``minatar`` package only when made)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="safevar.envs.four_rooms:FourRoomsEnv", max_episode_steps=500)
    for obs_mode, env_id in OBS_MODE_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="safevar.envs.four_rooms:FourRoomsEnv",
                kwargs={"obs_mode": obs_mode},
                max_episode_steps=500,
            )
    if POINT_MASS_ENV_ID not in gym.registry:
        gym.register(
            id=POINT_MASS_ENV_ID,
            entry_point="safevar.envs.frozen_point_mass:FrozenPointMassEnv",
            max_episode_steps=100,
        )
    for env_id, game in MINATAR_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="safevar.envs.minatar:MinAtarEnv",
                kwargs={"game": game},
                max_episode_steps=MINATAR_MAX_EPISODE_STEPS,
            )


__all__ = [
    "ENV_ID",
    "FOUR_ROOMS_FROZEN",
    "FourRoomsEnv",
    "FrozenPointMassEnv",
    "MINATAR_IDS",
    "MinAtarEnv",
    "OBS_MODES",
    "OBS_MODE_IDS",
    "POINT_MASS_ENV_ID",
    "SparseModel",
    "TabularModel",
    "build_model",
    "from_toy_text",
    "make_model",
    "observations_of_states",
    "parse_layout",
    "register_envs",
    "state_of_observation",
]
