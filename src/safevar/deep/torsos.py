"""Batched torsos for K trials: an observation ``[K, rows, *obs_shape]`` becomes features ``[K, rows, features]``.

:func:`make_torso` builds one of three (``kind``):

* ``"mlp"``: the observation flattened, two tanh layers of width ``hidden`` (:func:`safevar.deep.networks.mlp`'s
  hidden part: orthogonal init, gain sqrt 2, zero biases);
* ``"minatar"``: the torso of MinAtar's reference actor-critic (Young & Tian 2019): a 3 x 3 convolution with stride
  1 and 16 channels, ReLU, flatten, a linear layer of 128, ReLU (for ``[C, 10, 10]`` inputs: 1,024 flat features);
* ``"nature"``: the Nature DQN CNN (Mnih et al. 2015): the input divided by 255, convolutions 32 8 x 8 / 4,
  64 4 x 4 / 2, 64 3 x 3 / 1 with ReLUs, flatten, a linear layer of 512, ReLU (``[4, 84, 84]`` -> 3,136 -> 512).

Every layer is initialised orthogonally with gain sqrt 2 and zero biases (CleanRL's Atari PPO), trial k drawing
only from ``generators[k]``, layer by layer. Parameters carry a leading trial axis in the layout of the torch module
they stand for (:class:`BatchedConv2d`: ``weight [K, out, in, kh, kw]``, ``bias [K, out]``, ``nn.Conv2d``'s after
the trial axis; :class:`safevar.deep.networks.BatchedLinear` as there), so :class:`~safevar.deep.networks.
ParameterBuffer` flattens them unchanged and its per-trial state dicts are those of the plain single-trial
``nn.Sequential`` (``nn.Flatten``, ``nn.Conv2d``, ``nn.Linear``, activations at the same indices; the
``"nature"`` torso's first entry is the parameter-free scaling, :class:`Scale`).

How the trial axis goes through a convolution. A grouped convolution (``[rows, K * C, H, W]`` with ``groups=K``)
is the obvious way, but its numbers for trial k depend on K on this CPU (the convolution backend picks its
algorithm and blocking by the whole shape): ``benchmarks/bench_torsos.py`` measured trial k's output in a batch of 5
against the batch of one at 3e-7 (MinAtar torso) and 9e-7 (Nature CNN) of the output's largest magnitude, i.e. the
last bits, in the forward pass alone. So a convolution here is an explicit im2col: the input is kept channels-last,
its patches are copied out (:func:`im2col`, no arithmetic) and multiplied by the weights with one
``torch.baddbmm`` over the trial axis, the same kernel as ``BatchedLinear``, which with ``MKL_CBWR`` set (importing
:mod:`safevar.deep` does it) and one torch thread gives trial k the same bits whatever K is. The tests check
forward outputs and gradients bit for bit against the batch of one. As for :func:`~safevar.deep.networks.mlp`,
callers should pad their row counts to a multiple of :data:`~safevar.deep.networks.ROW_ALIGN` with
:func:`~safevar.deep.networks.pad_rows` (tanh's vectorised and scalar paths round differently). The speed cost
against the grouped convolution is measured in ``benchmarks/bench_torsos.py``.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Sequence

import torch
from torch import nn

from safevar.deep.networks import BatchedLinear, orthogonal_init

TORSO_KINDS = ("mlp", "minatar", "nature")
GAIN = math.sqrt(2)


class BatchedConv2d(nn.Module):
    """A 2-d convolution (no padding) per trial on channels-last inputs: ``[K, rows, H, W, C] -> [K, rows, H', W',
    out]``, ``H' = (H - kh) // stride + 1``; ``weight [K, out, C, kh, kw]``, ``bias [K, out]``."""

    def __init__(self, trials: int, n_in: int, n_out: int, kernel: int, stride: int = 1) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(trials, n_out, n_in, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(trials, n_out))
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        trials, n_out, n_in, kh, kw = self.weight.shape
        _, rows, height, width, _ = x.shape
        out_h, out_w = (height - kh) // self.stride + 1, (width - kw) // self.stride + 1
        patches = im2col(x, kh, kw, self.stride)
        weight = self.weight.reshape(trials, n_out, n_in * kh * kw).transpose(1, 2)
        y = torch.baddbmm(self.bias.unsqueeze(1), patches, weight)
        return y.view(trials, rows, out_h, out_w, n_out)

    def extra_repr(self) -> str:
        trials, n_out, n_in, kh, _ = self.weight.shape
        return f"trials={trials}, in={n_in}, out={n_out}, kernel={kh}, stride={self.stride}"


# per thread, a one-element list: (weak reference to the input's base tensor, key, patches) of the last input
# without a gradient (:func:`im2col`), or None
_last_patches = threading.local()


def im2col(x: torch.Tensor, kh: int, kw: int, stride: int) -> torch.Tensor:
    """The patches of channels-last ``x [K, rows, H, W, C]``: ``[K, rows * H' * W', C * kh * kw]``, each row one
    output position's window flattened in ``nn.Conv2d``'s weight order (C, kh, kw); a contiguous copy, no arithmetic.

    An input that needs a gradient goes through ``Tensor.unfold`` (whose backward sums the overlapping windows).
    An input that does not (the observations: a torso's first convolution) has its patches kept for the next call
    in the same thread while the input lives: a deep agent's separate actor, critic and variance-critic torsos read
    the same observations one after the other, and so cut them into patches once. The key is the tensor the input
    views (its ``_base``, held by a weak reference whose death drops the patches) with the view's offset, shape and
    strides and the version counter the views share (an in-place change bumps it, so a stale hit cannot happen).
    With stride 1 (the MinAtar torso) the patches are copied as ``kh * kw`` shifted slices stacked on a last axis
    (each slice's rows are contiguous runs of W' * C floats), the same numbers several times faster than unfold's
    strided copy; with a larger stride (the Nature CNN's 8 x 8 / 4) the slices are runs of C floats and unfold is
    faster (``benchmarks/bench_torsos.py`` times both)."""
    trials, rows, height, width, channels = x.shape
    out_h, out_w = (height - kh) // stride + 1, (width - kw) // stride + 1
    size = (trials, rows * out_h * out_w, channels * kh * kw)
    if x.requires_grad:
        return unfold_patches(x, kh, kw, stride, size)
    base = x if x._base is None else x._base
    key = (x.storage_offset(), tuple(x.shape), x.stride(), x.dtype, x._version, kh, kw, stride)
    slot = getattr(_last_patches, "slot", None)
    if slot is None:
        slot = _last_patches.slot = [None]
    entry = slot[0]
    if entry is not None and entry[0]() is base and entry[1] == key:
        return entry[2]
    if stride == 1:
        spans = [x[:, :, i : i + out_h, j : j + out_w] for i in range(kh) for j in range(kw)]
        patches = torch.stack(spans, -1).reshape(size)  # [K, rows, H', W', C, kh * kw] flattened
    else:
        patches = unfold_patches(x, kh, kw, stride, size)

    def forget(ref: weakref.ref, slot: list = slot) -> None:  # the input is gone: so are its patches
        if slot[0] is not None and slot[0][0] is ref:
            slot[0] = None

    slot[0] = (weakref.ref(base, forget), key, patches)
    return patches


def unfold_patches(
    x: torch.Tensor, kh: int, kw: int, stride: int, size: tuple[int, int, int]
) -> torch.Tensor:
    """:func:`im2col` by ``Tensor.unfold``: windows ``[K, rows, H', W', C, kh, kw]`` copied into ``size``."""
    return x.unfold(2, kh, stride).unfold(3, kw, stride).reshape(size)


def orthogonal_init_conv(layer: BatchedConv2d, gain: float, generators: Sequence[torch.Generator]) -> None:
    """Orthogonal weights (as ``nn.init.orthogonal_`` on an ``nn.Conv2d`` weight) and zero biases, per trial."""
    with torch.no_grad():
        for k, generator in enumerate(generators):
            weight = torch.empty(layer.weight.shape[1:])
            nn.init.orthogonal_(weight, gain, generator=generator)
            layer.weight[k] = weight
        layer.bias.zero_()


class Scale(nn.Module):
    """``x * factor`` (no parameters): the Nature CNN's division of pixel values by 255."""

    def __init__(self, factor: float) -> None:
        super().__init__()
        self.factor = factor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.factor


class Flatten(nn.Module):
    """``[K, rows, *shape] -> [K, rows, prod(shape)]`` (as ``nn.Flatten`` on one trial's ``[rows, *shape]``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(*x.shape[:2], -1)


class ChannelsLast(nn.Module):
    """``[K, rows, C, H, W] -> [K, rows, H, W, C]``: observations come channels first, the convolutions here run
    channels last."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.permute(0, 1, 3, 4, 2)


class ConvFlatten(nn.Module):
    """Channels-last feature maps ``[K, rows, H, W, C]`` flattened in ``nn.Flatten``'s (C, H, W) order."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.permute(0, 1, 4, 2, 3).reshape(*x.shape[:2], -1)


class Torso(nn.Sequential):
    """An ``nn.Sequential`` of batched layers with the width of its output, :attr:`features`."""

    def __init__(self, *layers: nn.Module, features: int) -> None:
        super().__init__(*layers)
        self.features = features


def make_torso(
    kind: str, generators: Sequence[torch.Generator], obs_shape: tuple[int, ...], hidden: int = 64
) -> nn.Module:
    """The torso ``kind`` (:data:`TORSO_KINDS`) for K = ``len(generators)`` trials: ``[K, rows, *obs_shape]``
    (float) -> ``[K, rows, features]``; ``hidden`` is the width of the ``"mlp"`` torso only."""
    trials = len(generators)
    obs_shape = tuple(int(n) for n in obs_shape)
    if trials < 1:
        raise ValueError("make_torso needs at least one generator (one per trial)")
    if kind == "mlp":
        n_in = math.prod(obs_shape)
        layers = [BatchedLinear(trials, n_in, hidden), BatchedLinear(trials, hidden, hidden)]
        for layer in layers:
            orthogonal_init(layer, GAIN, generators)
        return Torso(Flatten(), layers[0], nn.Tanh(), layers[1], nn.Tanh(), features=hidden)
    if kind not in ("minatar", "nature"):
        raise ValueError(f"unknown torso {kind!r}; known: {', '.join(TORSO_KINDS)}")
    if len(obs_shape) != 3:
        raise ValueError(f"a {kind} torso needs [C, H, W] observations, got shape {obs_shape}")
    channels, height, width = obs_shape
    specs = [(16, 3, 1)] if kind == "minatar" else [(32, 8, 4), (64, 4, 2), (64, 3, 1)]
    dense = 128 if kind == "minatar" else 512
    layers: list[nn.Module] = [] if kind == "minatar" else [Scale(1.0 / 255.0)]
    layers.append(ChannelsLast())
    n_in = channels
    for n_out, kernel, stride in specs:
        height, width = (height - kernel) // stride + 1, (width - kernel) // stride + 1
        if height < 1 or width < 1:
            raise ValueError(f"observations of shape {obs_shape} are too small for the {kind} torso")
        conv = BatchedConv2d(trials, n_in, n_out, kernel, stride)
        orthogonal_init_conv(conv, GAIN, generators)
        layers += [conv, nn.ReLU()]
        n_in = n_out
    linear = BatchedLinear(trials, n_in * height * width, dense)
    orthogonal_init(linear, GAIN, generators)
    layers += [ConvFlatten(), linear, nn.ReLU()]
    return Torso(*layers, features=dense)


def plain_torso(kind: str, obs_shape: tuple[int, ...], hidden: int = 64) -> nn.Sequential:
    """The single-trial torch module a trial's state dict belongs to (``nn.Conv2d`` on ``[rows, C, H, W]``): the
    same indices as :func:`make_torso`'s layers, so ``plain.load_state_dict(buffer.trial_state(k), strict=False)``
    works. For checks and for using a trained trial outside safevar."""
    batched = make_torso(kind, [torch.Generator()], obs_shape, hidden)
    plain: list[nn.Module] = []
    for layer in batched:
        if isinstance(layer, BatchedConv2d):
            _, n_out, n_in, kernel, _ = layer.weight.shape
            plain.append(nn.Conv2d(n_in, n_out, kernel, layer.stride))
        elif isinstance(layer, BatchedLinear):
            _, n_in, n_out = layer.weight.shape
            plain.append(nn.Linear(n_in, n_out))
        elif isinstance(layer, Flatten | ConvFlatten):
            plain.append(nn.Flatten())
        elif isinstance(layer, ChannelsLast):
            plain.append(nn.Identity())
        else:
            plain.append(layer)
    return nn.Sequential(*plain)
