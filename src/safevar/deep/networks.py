"""Networks, parameters and Adam for K independent trials at once: every tensor has a leading trial axis.

A batch of K trials is one program: an MLP layer holds ``weight [K, in, out]`` and ``bias [K, 1, out]`` and runs
``torch.baddbmm`` over inputs ``[K, rows, in]``; the parameters of each network live in one ``[K, P]`` buffer
(:class:`ParameterBuffer`), whose per-trial gradient norm is clipped row by row and which :class:`BatchedAdam`
updates element-wise with a step counter per trial. Nothing mixes rows, so trial k follows the same numbers as
the same trial run alone (a batch of one); ``tests/test_deep_batch.py`` checks it bit for bit.

Keeping trial k's numbers independent of K at the last bit needs three things, each measured on this project's
CPU (``tests/test_deep_batch.py`` fails if one is missing):

* every element-wise kernel takes the same (vectorised) path for trial k whatever K is: CPU kernels handle a
  tensor's last ``N mod 16`` elements with scalar code, which may round differently. So each buffer row is padded
  to a multiple of :data:`ROW_ALIGN` elements and callers pad their row counts with :func:`pad_rows`;
* MKL's GEMM gives results that depend on the memory alignment of each trial's slice unless its conditional
  numerical reproducibility is on: importing :mod:`safevar.deep` sets ``MKL_CBWR=AUTO`` unless it is set already
  (it must happen before torch's first matrix product; it did not change the speed measurably here);
* a layer with one input or one output is a matrix-vector product, for which BLAS picks another kernel for one
  trial than for several: those layers are computed element-wise instead;

and one torch thread (``torch_threads=1``, the default): with more, a reduction over one trial may be split over
threads when K is small and not when K is large.

Per-trial checkpoints use the layout of ``torch.nn.Linear`` (``weight [out, in]``, ``bias [out]``) and the key names
of ``nn.Sequential``, so a trial's state dict is the one a plain single-trial network would have.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

ROW_ALIGN = 64  # elements; a multiple of every vector width the CPU kernels use (2 x 16 floats with AVX-512)


def pad_rows(x: torch.Tensor, multiple: int = ROW_ALIGN) -> torch.Tensor:
    """Pad dimension 1 of ``[K, rows, ...]`` with zeros up to a multiple of ``multiple`` rows."""
    rows = x.shape[1]
    extra = -rows % multiple
    if not extra:
        return x
    return torch.cat([x, x.new_zeros((x.shape[0], extra, *x.shape[2:]))], dim=1)


class BatchedLinear(nn.Module):
    """``y[k] = x[k] @ weight[k] + bias[k]`` for every trial k: ``x [K, rows, in] -> [K, rows, out]``."""

    def __init__(self, trials: int, n_in: int, n_out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(trials, n_in, n_out))
        self.bias = nn.Parameter(torch.zeros(trials, 1, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, n_in, n_out = self.weight.shape
        if n_out == 1:  # a matrix-vector product: BLAS picks another kernel for one trial than for several
            return (x * self.weight.transpose(1, 2)).sum(-1, keepdim=True) + self.bias
        if n_in == 1:
            return x * self.weight + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


def gaussian_log_prob(actions: torch.Tensor, mean: torch.Tensor, logstd: torch.Tensor) -> torch.Tensor:
    """``log N(a; mean, exp(logstd)^2)`` of a diagonal Gaussian, summed over the last (action) axis; the three
    arguments broadcast against each other."""
    z = (actions - mean) * torch.exp(-logstd)
    return (-0.5 * z * z - logstd - 0.5 * math.log(2 * math.pi)).sum(-1)


def orthogonal_init(layer: BatchedLinear, gain: float, generators: Sequence[torch.Generator]) -> None:
    """Orthogonal weights (gain ``gain``) and zero biases, trial k drawing from ``generators[k]`` only."""
    _, n_in, n_out = layer.weight.shape
    with torch.no_grad():
        for k, generator in enumerate(generators):
            weight = torch.empty(n_out, n_in)
            nn.init.orthogonal_(weight, gain, generator=generator)
            layer.weight[k] = weight.T
        layer.bias.zero_()


def mlp(
    generators: Sequence[torch.Generator], n_in: int, n_out: int, hidden: int, out_gain: float
) -> nn.Sequential:
    """Two tanh hidden layers, orthogonal init (gain sqrt 2 inside, ``out_gain`` at the output), K trials."""
    trials = len(generators)
    layers = [
        BatchedLinear(trials, n_in, hidden),
        nn.Tanh(),
        BatchedLinear(trials, hidden, hidden),
        nn.Tanh(),
        BatchedLinear(trials, hidden, n_out),
    ]
    for layer, gain in zip(layers[::2], (math.sqrt(2), math.sqrt(2), out_gain), strict=True):
        orthogonal_init(layer, gain, generators)
    return nn.Sequential(*layers)


def _to_trial(name: str, block: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """One trial's slice of a batched parameter in ``nn.Linear`` layout."""
    if name.endswith("weight") and len(shape) == 3:
        return block.view(shape[1:]).T.contiguous()
    if name.endswith("bias") and len(shape) == 3:
        return block.view(shape[2]).clone()
    return block.view(shape[1:]).clone()


def _from_trial(name: str, tensor: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    expected = (shape[2], shape[1]) if name.endswith("weight") and len(shape) == 3 else None
    if expected is not None:
        if tuple(tensor.shape) != expected:
            raise RuntimeError(f"{name} has shape {tuple(tensor.shape)}, expected {expected}")
        return tensor.T.reshape(-1)
    want = (shape[2],) if name.endswith("bias") and len(shape) == 3 else tuple(shape[1:])
    if tuple(tensor.shape) != want:
        raise RuntimeError(f"{name} has shape {tuple(tensor.shape)}, expected {want}")
    return tensor.reshape(-1)


class ParameterBuffer:
    """Every parameter of ``module`` (all with a leading trial axis) as views of one ``[K, P]`` buffer.

    ``P`` is padded to a multiple of :data:`ROW_ALIGN`; the padding stays zero. :meth:`grad` gathers the gradients
    into the same layout, so clipping and Adam run as a few row-wise operations over the whole network.
    """

    def __init__(self, module: nn.Module) -> None:
        named = list(module.named_parameters())
        self.trials = named[0][1].shape[0]
        self.names = [name for name, _ in named]
        self.shapes = [p.shape for _, p in named]
        sizes = [int(np.prod(shape[1:])) for shape in self.shapes]
        self.offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        used = int(self.offsets[-1])
        self.pad = -used % ROW_ALIGN
        self.data = torch.zeros(self.trials, used + self.pad)
        self.params: list[nn.Parameter] = []
        for (name, param), a, b in zip(named, self.offsets[:-1], self.offsets[1:], strict=True):
            self.data[:, a:b] = param.detach().reshape(self.trials, -1)
            view = nn.Parameter(self.data[:, a:b].view(param.shape))
            owner, _, leaf = name.rpartition(".")
            setattr(module.get_submodule(owner) if owner else module, leaf, view)
            self.params.append(view)

    def grad(self) -> torch.Tensor:
        """The gradients as one ``[K, P]`` tensor (zeros where a parameter got none)."""
        parts = [
            p.grad.reshape(self.trials, -1)
            if p.grad is not None
            else torch.zeros_like(p).reshape(self.trials, -1)
            for p in self.params
        ]
        if self.pad:
            parts.append(self.data.new_zeros(self.trials, self.pad))
        return torch.cat(parts, dim=1)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def trial_state(self, k: int, source: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Trial k's tensors (``source`` rows, by default the parameters) in ``nn.Linear`` layout."""
        row = (self.data if source is None else source)[k]
        return {
            name: _to_trial(name, row[a:b], shape)
            for name, shape, a, b in zip(
                self.names, self.shapes, self.offsets[:-1], self.offsets[1:], strict=True
            )
        }

    def load_trial_state(
        self, k: int, state: dict[str, torch.Tensor], target: torch.Tensor | None = None
    ) -> None:
        """Write trial k's tensors (as :meth:`trial_state` gives them) into row k of ``target`` (or the params)."""
        row = (self.data if target is None else target)[k]
        missing = set(self.names) - set(state)
        if missing:
            raise KeyError(f"missing {sorted(missing)[0]}")
        with torch.no_grad():
            for name, shape, a, b in zip(
                self.names, self.shapes, self.offsets[:-1], self.offsets[1:], strict=True
            ):
                row[a:b] = _from_trial(name, state[name].to(torch.float32), shape)


def clip_grad_norm_per_trial(grad: torch.Tensor, max_norm: float) -> torch.Tensor:
    """In place: scale row k of ``grad [K, P]`` by ``min(1, max_norm / (||grad_k|| + 1e-6))``; the norms."""
    norms = torch.linalg.vector_norm(grad, dim=1, keepdim=True)
    grad.mul_(torch.clamp(max_norm / (norms + 1e-6), max=1.0))
    return norms.squeeze(1)


class BatchedAdam:
    """Adam (Kingma & Ba 2015, torch's formulation and defaults but ``eps``) with one step counter per trial.

    ``m <- lerp(m, g, 1 - b1)``, ``v <- b2 v + (1 - b2) g^2``,
    ``p <- p + (-lr / (1 - b1^t) * m) / (sqrt(v) / sqrt(1 - b2^t) + eps)``, element-wise, one buffer per network
    (each with its own learning rate). A trial that is not ``active`` keeps its parameters, moments and step.
    The buffers named in ``sgd`` (indices) take plain gradient steps instead, ``p <- p - lr g`` (their moments stay
    0): a step proportional to the gradient, where Adam's is scale-free.
    """

    def __init__(
        self,
        buffers: Sequence[ParameterBuffer],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-5,
        sgd: Sequence[int] = (),
    ) -> None:
        self.buffers = list(buffers)
        self.betas, self.eps = betas, eps
        self.sgd = frozenset(sgd)
        self.exp_avg = [torch.zeros_like(b.data) for b in self.buffers]
        self.exp_avg_sq = [torch.zeros_like(b.data) for b in self.buffers]
        self.steps = np.zeros(self.buffers[0].trials, np.int64)

    @torch.no_grad()
    def step(
        self, grads: Sequence[torch.Tensor], lrs: Sequence[float], active: np.ndarray | None = None
    ) -> None:
        b1, b2 = self.betas
        if active is not None and active.all():
            active = None
        steps = self.steps + (1 if active is None else active.astype(np.int64))
        bc1 = [1 - b1 ** max(int(t), 1) for t in steps]
        # as torch.optim.Adam: the step -lr / (1 - b1^t) and sqrt(1 - b2^t) in double, applied as float32
        bc2_sqrt = torch.tensor([[math.sqrt(1 - b2 ** max(int(t), 1))] for t in steps])
        mask = None if active is None else torch.from_numpy(active)[:, None]
        for i, (buffer, m, v, g, lr) in enumerate(
            zip(self.buffers, self.exp_avg, self.exp_avg_sq, grads, lrs, strict=True)
        ):
            if i in self.sgd:
                buffer.data.add_(g if mask is None else torch.where(mask, g, 0.0), alpha=-lr)
                continue
            step = torch.tensor([[-(lr / c)] for c in bc1])
            if mask is None:  # in place: the common case, a few passes over [K, P]
                m.lerp_(g, 1 - b1)
                v.mul_(b2).addcmul_(g, g, value=1 - b2)
                denom = v.sqrt().div_(bc2_sqrt).add_(self.eps)
                buffer.data.addcdiv_(m * step, denom)
                continue
            new_m = torch.lerp(m, g, 1 - b1)
            new_v = (v * b2).addcmul_(g, g, value=1 - b2)
            denom = new_v.sqrt().div_(bc2_sqrt).add_(self.eps)
            update = torch.addcdiv(torch.zeros_like(m), new_m * step, denom)
            m.copy_(torch.where(mask, new_m, m))
            v.copy_(torch.where(mask, new_v, v))
            buffer.data.add_(torch.where(mask, update, 0.0))
        self.steps = steps

    def trial_state(self, k: int) -> dict[str, object]:
        return {
            "step": int(self.steps[k]),
            "exp_avg": [b.trial_state(k, m) for b, m in zip(self.buffers, self.exp_avg, strict=True)],
            "exp_avg_sq": [b.trial_state(k, v) for b, v in zip(self.buffers, self.exp_avg_sq, strict=True)],
        }

    def load_trial_state(self, k: int, state: dict[str, object]) -> None:
        if len(state["exp_avg"]) != len(self.buffers):  # type: ignore[arg-type]
            raise KeyError("optimizer groups")
        self.steps[k] = int(state["step"])  # type: ignore[call-overload]
        for i, buffer in enumerate(self.buffers):
            buffer.load_trial_state(k, state["exp_avg"][i], self.exp_avg[i])  # type: ignore[index]
            buffer.load_trial_state(k, state["exp_avg_sq"][i], self.exp_avg_sq[i])  # type: ignore[index]
