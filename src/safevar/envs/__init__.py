"""Environments: the paper's Four Rooms with a frozen hallway, and exact tabular models of finite MDPs."""

from safevar.envs.four_rooms import FOUR_ROOMS_FROZEN, FourRoomsEnv, build_model, parse_layout
from safevar.envs.frozen_point_mass import FrozenPointMassEnv
from safevar.envs.model import SparseModel, TabularModel, from_toy_text, make_model

ENV_ID = "safevar/FourRooms-v0"
POINT_MASS_ENV_ID = "safevar/FrozenPointMass-v0"


def register_envs() -> None:
    """Register ``safevar/FourRooms-v0`` and ``safevar/FrozenPointMass-v0`` with Gymnasium (idempotent; runs on
    ``import safevar``)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="safevar.envs.four_rooms:FourRoomsEnv", max_episode_steps=500)
    if POINT_MASS_ENV_ID not in gym.registry:
        gym.register(
            id=POINT_MASS_ENV_ID,
            entry_point="safevar.envs.frozen_point_mass:FrozenPointMassEnv",
            max_episode_steps=100,
        )


__all__ = [
    "ENV_ID",
    "FOUR_ROOMS_FROZEN",
    "FourRoomsEnv",
    "FrozenPointMassEnv",
    "POINT_MASS_ENV_ID",
    "SparseModel",
    "TabularModel",
    "build_model",
    "from_toy_text",
    "make_model",
    "parse_layout",
    "register_envs",
]
