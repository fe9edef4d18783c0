"""Named settings of the tabular agents' configs, as data: ``safevar train safe-ac --preset NAME``.

``PRESETS[algorithm][name]`` maps config fields to values; ``"paper"`` is the paper's setting (the configs'
defaults). A flag given on the command line overrides the preset's value of that field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "safe-ac": {
        "paper": {},
        "frontier": {"episodes": 40000, "lr_theta": 0.0001, "lr_critic": 0.05, "lr_sigma": 0.005},
    },
    "safe-oc": {
        "paper": {},
        "frontier": {"episodes": 20000, "lr_intra": 0.01},
        # Bacon et al. (2017)'s tabular Option-Critic on Four Rooms (lr 0.5 / 0.25 / 0.25, temperature 0.01, softmax
        # on Q_Omega at 0.01, constant critic steps, 1000 episodes) for a goal reward of 50 where theirs is 1: the
        # policy and termination steps and the option temperature act on values 50 times larger, so they are scaled
        # by 1/50 (0.25 -> 0.005, 0.01 -> 0.5; an intra-option logit moves by lr_intra / temperature per unit of
        # advantage, so scaling lr_intra is enough); the critics' constant steps are scale-free.
        "option-critic": {
            "episodes": 1000,
            "lr_critic": 0.5,
            "lr_intra": 0.005,
            "lr_term": 0.005,
            "temperature": 0.01,
            "policy_over_options": "softmax-q",
            "option_temperature": 0.5,
            "critic_bias": "keep",
        },
    },
}


def preset_overrides(algorithm: str, name: str, config_cls: type, given: Mapping[str, Any]) -> dict[str, Any]:
    """The values of preset ``name`` for the fields of ``config_cls`` that ``given`` (the parsed flags) leaves unset.

    An unknown preset is a one-line ``ValueError`` listing the known ones.
    """
    known = PRESETS[algorithm]
    if name not in known:
        raise ValueError(f"unknown preset {name!r} for {algorithm}; known presets: {', '.join(known)}")
    fields = {f.name for f in dataclasses.fields(config_cls)}
    values = known[name]
    unknown = sorted(set(values) - fields)
    if unknown:  # a defect of this module, not of the command line
        raise ValueError(f"preset {name!r} of {algorithm} sets unknown fields: {', '.join(unknown)}")
    return {k: v for k, v in values.items() if given.get(k) is None}
