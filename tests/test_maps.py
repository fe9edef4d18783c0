"""Named maps: ``layout=`` takes a name of MAPS as well as an ASCII map."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import safevar  # noqa: F401  (registers safevar/FourRooms-v0)
from safevar import exact
from safevar.envs import ENV_ID, FOUR_ROOMS_FROZEN, build_model, parse_layout
from safevar.envs.four_rooms import MAPS


def test_a_name_stands_for_its_map():
    assert np.array_equal(build_model("four-rooms").P, build_model(FOUR_ROOMS_FROZEN).P)
    for name, layout in MAPS.items():
        assert parse_layout(name)["goal"] == parse_layout(layout)["goal"]
        env = gym.make(ENV_ID, layout=name)
        assert env.unwrapped.model.n_states == build_model(layout).n_states
        env.close()


def test_an_unknown_name_is_a_one_line_error_listing_the_maps():
    with pytest.raises(ValueError, match=r"unknown map 'brige'; known maps: four-rooms, bridge, ledge"):
        build_model("brige")


@pytest.mark.parametrize("name", ["bridge", "ledge"])
def test_new_maps_have_a_frozen_shortcut_and_a_safe_detour(name):
    """The risk-neutral optimum crosses the frozen cells; a policy that avoids them loses little mean and much std."""
    model = build_model(name)
    front = exact.frontier(model, 0.99)
    assert model.frozen.sum() >= 5
    best = front.envelope[-1]
    assert exact.evaluate(model, front.policies[best], 0.99).visitation[model.frozen].sum() > 0.05
    low = front.envelope[0]
    assert front.std[low] < 0.5 * front.std[best]
    assert front.mean[best] - front.mean[low] < 0.1 * front.mean[best]
