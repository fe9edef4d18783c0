"""Typed, frozen configs and the command-line flags generated from them.

Each algorithm has one frozen dataclass. A field is declared with :func:`arg`, which keeps the help text right under
the field's name; :func:`add_config_arguments` turns every field into a flag (``lr_theta`` -> ``--lr-theta``), so a
new field is a new flag with no extra code. Validation lives in each config's ``__post_init__`` and raises
``ValueError`` with a one-line message that the CLI prints as it is.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from collections.abc import Iterable, Sequence
from typing import Any


def arg(default: Any, help: str, **kwargs: Any) -> Any:  # noqa: A002 - mirrors argparse's own name
    """A config field with its help text; ``default`` may be a callable factory for mutable defaults."""
    metadata = {"help": help}
    if callable(default) and not isinstance(default, type):
        return dataclasses.field(default_factory=default, metadata=metadata, **kwargs)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def flag_name(field_name: str) -> str:
    return "--" + field_name.replace("_", "-")


def _resolve(cls: type, name: str) -> Any:
    hints = typing.get_type_hints(cls)
    return hints[name]


def _scalar_parser(tp: Any):
    if tp is bool:
        return _parse_bool
    if tp in (int, float, str):
        return tp
    return str


def _parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in {"1", "true", "yes", "on"}:
        return True
    if lowered in {"0", "false", "no", "off"}:
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _is_number_or_per_option(tp: Any) -> bool:
    """``float | tuple[float, ...]`` (a psi or a budget: one number, or one value per option)."""
    if typing.get_origin(tp) not in (typing.Union, types.UnionType):
        return False
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    return len(args) == 2 and float in args and any(typing.get_origin(a) is tuple for a in args)


class NumbersError(argparse.ArgumentTypeError, ValueError):
    """Text that is not a number or comma-separated numbers: as an argparse ``type`` error it is argparse's own
    one-line error, and code that reads the text itself gets a ValueError (the CLI's one-line error)."""


def number_or_per_option(text: Any, name: str = "the value") -> float | tuple[float, ...]:
    """``"0.1"`` -> 0.1, ``"8,8,20,20"`` -> (8.0, 8.0, 20.0, 20.0): the text form of a value that is one number or
    one per option (psi, a std budget); a :class:`NumbersError` naming ``name`` otherwise."""
    try:
        values = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        raise NumbersError(
            f"{name} must be a number or comma-separated numbers (one per option), got {text!r}"
        ) from None
    return values[0] if len(values) == 1 else values


def parse_number_or_per_option(text: str) -> float | tuple[float, ...]:
    """:func:`number_or_per_option` as the ``type`` of a generated flag."""
    return number_or_per_option(text)


def add_config_arguments(
    parser: argparse.ArgumentParser,
    config_cls: type,
    *,
    exclude: Iterable[str] = (),
    group_title: str | None = None,
) -> None:
    """Add one flag per field of ``config_cls``; defaults are left as ``None`` so only flags given override."""
    excluded = set(exclude)
    group = parser.add_argument_group(group_title or f"{config_cls.__name__} fields")
    for field in dataclasses.fields(config_cls):
        if field.name in excluded or not field.init:
            continue
        tp, _ = _unwrap_optional(_resolve(config_cls, field.name))
        default = (
            field.default if field.default is not dataclasses.MISSING else field.default_factory()  # type: ignore[misc]
        )
        help_text = field.metadata.get("help", "")
        origin = typing.get_origin(tp)
        kwargs: dict[str, Any] = {"default": None, "dest": field.name}
        if _is_number_or_per_option(tp):
            kwargs.update(type=parse_number_or_per_option, metavar="X[,X...]")
        elif origin is tuple:
            inner = typing.get_args(tp)[0] if typing.get_args(tp) else str
            kwargs.update(nargs="+", type=_scalar_parser(inner), metavar=inner.__name__.upper())
        else:
            kwargs.update(type=_scalar_parser(tp), metavar=getattr(tp, "__name__", "VALUE").upper())
        shown = json.dumps(list(default) if isinstance(default, tuple) else default)
        text = f"{help_text} (default: {shown})".replace("%", "%%")  # argparse formats help with %
        group.add_argument(flag_name(field.name), help=text, **kwargs)


def config_from_args(
    config_cls: type, args: argparse.Namespace, *, exclude: Iterable[str] = (), **overrides: Any
) -> Any:
    """Build ``config_cls`` from the flags that were given, plus ``overrides``; validation runs in the config.

    ``exclude`` names fields whose flags the command defines itself (e.g. ``--psi`` taking several values).
    """
    excluded = set(exclude)
    values: dict[str, Any] = {}
    for field in dataclasses.fields(config_cls):
        if not field.init or field.name in excluded:
            continue
        given = getattr(args, field.name, None)
        if given is not None:
            values[field.name] = tuple(given) if isinstance(given, list) else given
    values.update(overrides)
    return config_cls(**values)


def config_to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready dict of a config (tuples become lists)."""
    out = {}
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        out[field.name] = list(value) if isinstance(value, tuple) else value
    return out


def config_from_dict(config_cls: type, data: dict[str, Any]) -> Any:
    """Inverse of :func:`config_to_dict`; unknown keys are an error, missing keys take the defaults."""
    names = {f.name for f in dataclasses.fields(config_cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown {config_cls.__name__} fields: {', '.join(unknown)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return config_cls(**values)


def psi_text(psi: float | Sequence[float]) -> str:
    """A psi as the command line takes it: ``0.1`` -> ``"0.1"``; one per option, ``(0, 0.1)`` -> ``"0,0.1"``."""
    return ",".join(f"{p:g}" for p in psi) if isinstance(psi, list | tuple) else f"{psi:g}"


def check(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition``: the one-line errors of every config."""
    if not condition:
        raise ValueError(message)
