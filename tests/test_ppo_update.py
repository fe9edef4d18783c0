"""The PPO update loop (safevar.deep.ppo.update) against the plain loop it replaced, bit for bit."""

from __future__ import annotations

import types

import numpy as np
import pytest

torch = pytest.importorskip("torch")  # the deep extra

from safevar.deep import ppo  # noqa: E402 - after the importorskip
from safevar.deep.networks import BatchedAdam, ParameterBuffer, clip_grad_norm_per_trial, mlp  # noqa: E402


def test_shuffled_minibatches_equal_the_minibatches_gathered_one_by_one():
    k_trials, size, minibatch_size = 3, 10, 4  # two full minibatches and a short one of 2 rows
    generator = torch.Generator().manual_seed(0)
    data = (
        torch.randn(k_trials, size, 5, generator=generator),
        torch.randint(0, 7, (k_trials, size), generator=generator),  # int64, as the deep Safe OC's options
        torch.randn(k_trials, size, 2, 3, generator=generator),
        torch.randn(k_trials, size + 4, generator=generator)[:, :size],  # a non-contiguous slice, as logp_old
    )
    order = torch.stack([torch.randperm(size, generator=generator) for _ in range(k_trials)])
    rows_of = [x.reshape(k_trials * size, *x.shape[2:]) for x in data]
    got = list(
        ppo.shuffled_minibatches(rows_of, order + torch.arange(k_trials)[:, None] * size, minibatch_size)
    )
    trials = torch.arange(k_trials)[:, None]
    starts = range(0, size, minibatch_size)
    assert len(got) == len(starts) == 3
    for minibatch, start in zip(got, starts, strict=True):
        for x, y in zip(minibatch, data, strict=True):
            want = y[trials, order[:, start : start + minibatch_size]]
            assert x.dtype == want.dtype and x.shape == want.shape and x.stride() == want.stride()
            assert x.is_contiguous() and torch.equal(x, want)


def _reference_update(config, rngs, optimizer, buffers, lrs, data, losses):
    """The update loop as it was before the epoch-wide gather: one gather and one masked record per minibatch."""
    k_trials, size = data[0].shape[:2]
    trials = torch.arange(k_trials)[:, None]
    active = np.ones(k_trials, bool)
    last: dict[str, torch.Tensor] = {}
    clip_sum, minibatches = torch.zeros(k_trials), torch.zeros(k_trials)
    for _ in range(config.update_epochs):
        order = torch.from_numpy(np.stack([
            rng.permutation(size) if on else np.arange(size) for rng, on in zip(rngs, active, strict=True)
        ]))  # fmt: skip
        for start in range(0, size, config.minibatch_size):
            mb = order[:, start : start + config.minibatch_size]
            out = losses(tuple(x[trials, mb] for x in data))
            for buffer in buffers:
                buffer.zero_grad()
            out["total"].sum().backward()
            grads = [buffer.grad() for buffer in buffers]
            for grad in grads:
                clip_grad_norm_per_trial(grad, config.max_grad_norm)
            optimizer.step(grads, lrs, active)
            with torch.no_grad():
                now = torch.from_numpy(active)
                last = {
                    name: torch.where(now, value.detach(), last[name]) if name in last else value.detach()
                    for name, value in out.items()
                    if name not in ("total", "clip_fraction")
                }
                clip_sum += torch.where(now, out["clip_fraction"].detach(), 0.0)
                minibatches += now.float()
        if config.target_kl:
            active &= ~(last["approx_kl"].numpy() > config.target_kl)
            if not active.any():
                break
    stats = {name: value.numpy().astype(np.float64) for name, value in last.items()}
    stats["clip_fraction"] = (clip_sum / minibatches.clamp(min=1)).numpy().astype(np.float64)
    return stats


def _fit(update, target_kl: float, minibatch_size: int):
    """A regression of 4 trials (two MLPs, a policy-like and a critic-like loss) trained by ``update``."""
    k_trials, size, n_in = 4, 24, 3
    generators = [torch.Generator().manual_seed(seed) for seed in range(k_trials)]
    nets = [mlp(generators, n_in, 2, 8, 0.01), mlp(generators, n_in, 1, 8, 1.0)]
    buffers = [ParameterBuffer(net) for net in nets]
    optimizer = BatchedAdam(buffers)
    data_rng = torch.Generator().manual_seed(99)
    obs = torch.randn(k_trials, size, n_in, generator=data_rng)
    actions = torch.randn(k_trials, size, 2, generator=data_rng)
    targets = torch.randn(k_trials, size, generator=data_rng)
    logp_old = -(actions**2).sum(-1)

    def losses(mb):
        obs, actions, targets, logp_old = mb
        log_ratio = -((actions - nets[0](obs)) ** 2).sum(-1) - logp_old
        value = 0.5 * ((nets[1](obs).squeeze(-1) - targets) ** 2).mean(1)
        policy = -(log_ratio.exp() * targets).mean(1)
        return {"total": policy + value, "policy_loss": policy, "value_loss": value,
                **ppo.kl_and_clip(log_ratio, config)}  # fmt: skip

    config = types.SimpleNamespace(
        update_epochs=4, minibatch_size=minibatch_size, max_grad_norm=0.5, target_kl=target_kl, clip_coef=0.2
    )
    rngs = [np.random.default_rng(seed) for seed in range(k_trials)]
    stats = update(config, rngs, optimizer, buffers, [3e-3, 1e-3], (obs, actions, targets, logp_old), losses)
    return stats, [b.data.clone() for b in buffers], optimizer, [rng.random() for rng in rngs]


@pytest.mark.parametrize(("target_kl", "minibatch_size"), [(0.0, 6), (0.0, 7), (0.02, 6), (0.02, 5)])
def test_update_gives_the_numbers_of_the_plain_loop(target_kl, minibatch_size):
    stats, params, optimizer, draws = _fit(ppo.update, target_kl, minibatch_size)
    want_stats, want_params, want_optimizer, want_draws = _fit(_reference_update, target_kl, minibatch_size)
    if target_kl:  # the early stop takes its masked path: some trials stop, not all at once
        assert len(set(optimizer.steps.tolist())) > 1
    assert stats.keys() == want_stats.keys()
    for name in stats:
        assert np.array_equal(stats[name], want_stats[name]), name
    for got, want in zip(params, want_params, strict=True):
        assert torch.equal(got, want)
    for got, want in zip(optimizer.exp_avg + optimizer.exp_avg_sq, want_optimizer.exp_avg + want_optimizer.exp_avg_sq,
                         strict=True):  # fmt: skip
        assert torch.equal(got, want)
    assert np.array_equal(optimizer.steps, want_optimizer.steps)
    assert draws == want_draws  # every trial's minibatch generator ends where the plain loop leaves it
