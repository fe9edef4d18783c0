"""Running observation and return statistics, one set per trial (leading trial axis), in float64."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class RunningMeanStd:
    """Running mean and variance of batches per trial (Chan et al.'s parallel update).

    ``mean`` and ``var`` are ``[K, *shape]``; :meth:`update` takes ``[K, n, *shape]`` (n samples per trial) and
    never mixes trials.
    """

    def __init__(self, trials: int, shape: tuple[int, ...] = (), epsilon: float = 1e-4) -> None:
        self.shape = tuple(shape)
        self.mean = np.zeros((trials, *shape), np.float64)
        self.var = np.ones((trials, *shape), np.float64)
        self.count = np.full(trials, epsilon, np.float64)

    def update(self, batch: np.ndarray) -> None:
        batch_mean = batch.mean(axis=1)
        batch_var = batch.var(axis=1)
        n = batch.shape[1]
        count = self.count.reshape(-1, *([1] * len(self.shape)))
        delta = batch_mean - self.mean
        total = count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * count + batch_var * n + delta**2 * count * n / total
        self.var = m2 / total
        self.count = self.count + n

    def normalise(self, x: np.ndarray, clip: float) -> np.ndarray:
        """``clip((x - mean) / sqrt(var + 1e-8), -clip, clip)`` as float32, ``x [K, n, *shape]``."""
        scale = np.sqrt(self.var + 1e-8)[:, None]
        return np.clip((x - self.mean[:, None]) / scale, -clip, clip).astype(np.float32)

    def trial_state(self, k: int) -> dict[str, Any]:
        return {
            "mean": torch.from_numpy(np.array(self.mean[k])),
            "var": torch.from_numpy(np.array(self.var[k])),
            "count": float(self.count[k]),
        }

    def load_trial_state(self, k: int, state: dict[str, Any]) -> None:
        mean = state["mean"].numpy().astype(np.float64)
        if mean.shape != self.shape:
            raise ValueError(f"normalisation statistics have shape {mean.shape}, expected {self.shape}")
        self.mean[k], self.var[k], self.count[k] = mean, state["var"].numpy(), float(state["count"])


def normalise_obs(obs: np.ndarray, rms: RunningMeanStd | None, clip: float) -> np.ndarray:
    """Observations ``[K, n, dim]`` normalised with the trials' statistics (float32; unchanged without them)."""
    return obs.astype(np.float32) if rms is None else rms.normalise(obs, clip)
