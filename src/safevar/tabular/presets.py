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
