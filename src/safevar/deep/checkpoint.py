"""Checkpoints and run folders of deep agents: plain-tensor files, atomic writes, one folder per trial.

A checkpoint is a dict of tensors, numbers, strings and lists, written atomically with ``torch.save`` and read with
``torch.load(weights_only=True)`` (no arbitrary pickles). Each trial of a batch writes its own complete
checkpoint (networks, optimiser moments, normaliser statistics, random states, env snapshots) into its own folder,
so any trial can be evaluated, or resumed, on its own; a batch writes all of its trials at the same iteration.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from safevar.io import atomic_open, write_csv, write_json

CHECKPOINT_NAME = "checkpoint.pt"


def save_checkpoint(path: Path, ckpt: dict[str, Any]) -> None:
    import io

    import torch

    # torch's own file writer turns a full disk into "enforce fail at inline_container.cc"; a plain write of its
    # bytes makes it OSError ENOSPC (one line), and atomic_open leaves no partial file
    buffer = io.BytesIO()
    torch.save(ckpt, buffer)
    with atomic_open(path, "wb") as handle:
        handle.write(buffer.getbuffer())


def read_checkpoint(path: str | Path, name: str = "safevar") -> Any:
    """The contents of a checkpoint file, unvalidated (plain tensors and containers only); a missing file is a
    FileNotFoundError, a corrupt or unsafe one a one-line ValueError."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols before refusing them
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises many types for a bad file, with long advice; all mean the same to a user
        raise ValueError(
            f"{path} is not a readable {name} checkpoint (corrupt, truncated, or not a file of plain tensors)"
        ) from None


def load_checkpoint(
    path: str | Path, format_tag: str, versions: Sequence[int], name: str = "Safe PPO"
) -> dict[str, Any]:
    """Load and validate a checkpoint; a corrupt or foreign file is a one-line ValueError."""
    path = Path(path)
    ckpt = read_checkpoint(path, name)
    if not isinstance(ckpt, dict) or ckpt.get("format") != format_tag:
        raise ValueError(f"{path} is not a {name} checkpoint (no '{format_tag}' format tag)")
    if ckpt.get("version") not in versions:
        readable = ", ".join(str(v) for v in versions)
        raise ValueError(
            f"{path} has checkpoint version {ckpt.get('version')}, this safevar reads {readable}"
        )
    return ckpt


class _NullWriter:
    def add_scalar(self, *args: Any, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def summary_writer(log_dir: Path | None, purge_step: int | None) -> Any:
    """TensorBoard's SummaryWriter as a thin sink (a no-op without ``log_dir``); its imports warn on current
    Pythons (not ours to fix)."""
    if log_dir is None:
        return _NullWriter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from torch.utils.tensorboard import SummaryWriter

            return SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)
    except ImportError:  # pragma: no cover - tensorboard is in the deep extra
        warnings.warn("tensorboard is not installed: no event files are written", stacklevel=2)
        return _NullWriter()


class TrialFolder:
    """One trial's folder: ``config.json``, ``metrics.csv``, ``episodes.csv``, ``checkpoint.pt``, ``tensorboard/``."""

    def __init__(self, path: Path, config: dict[str, Any], tensorboard: bool, purge_step: int | None) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        write_json(path / "config.json", config)
        self.writer = summary_writer(path / "tensorboard" if tensorboard else None, purge_step)

    @property
    def checkpoint(self) -> Path:
        return self.path / CHECKPOINT_NAME

    def write(
        self,
        ckpt: dict[str, Any],
        metric_names: Sequence[str],
        metrics: list[list[float]],
        episodes: list[tuple[int, float, int]],
    ) -> None:
        save_checkpoint(self.checkpoint, ckpt)
        write_csv(self.path / "metrics.csv", metric_names, metrics)
        write_csv(self.path / "episodes.csv", ("global_step", "return", "length"), episodes)

    def close(self) -> None:
        self.writer.close()
