"""Batched torsos: shapes, trial k of a batch equals the batch of one bit for bit (outputs and gradients), a trial's
loss moves only its own parameters, per-trial state dicts in torch's layout against an independent reference."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

import torch.nn.functional as F  # noqa: E402 - after the importorskip

import safevar.deep  # noqa: E402, F401  (MKL_CBWR before the first matrix product)
from safevar.deep.networks import ParameterBuffer  # noqa: E402
from safevar.deep.torsos import TORSO_KINDS, im2col, make_torso, plain_torso  # noqa: E402

pytestmark = pytest.mark.deep

# kind, observation shape, rows per trial (the mlp's rows a multiple of ROW_ALIGN, as callers pad them; the CNNs
# also with a row count that is not)
CASES = [
    ("mlp", (104,), 64),
    ("mlp", (3, 13, 13), 64),
    ("minatar", (4, 10, 10), 64),
    ("minatar", (10, 10, 10), 37),
    ("nature", (4, 84, 84), 6),
]
NATURE_SPECS = [(8, 4), (4, 2), (3, 1)]  # (kernel, stride) of the Nature CNN's convolutions


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # safevar trains with one torch thread (networks.py)
    yield
    torch.set_num_threads(threads)


def generators(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def inputs(kind, shape, trials, rows, seed=0):
    x = torch.rand(trials, rows, *shape, generator=torch.Generator().manual_seed(seed))
    return x * 255.0 if kind == "nature" else x


@pytest.mark.parametrize(
    ("kind", "shape", "features"),
    [
        ("mlp", (104,), 64),
        ("minatar", (4, 10, 10), 128),
        ("minatar", (7, 10, 10), 128),
        ("minatar", (10, 10, 10), 128),
        ("minatar", (6, 10, 10), 128),
        ("minatar", (3, 13, 13), 128),  # Four Rooms pixels
        ("nature", (4, 84, 84), 512),
    ],
)
def test_output_shapes(kind, shape, features):
    torso = make_torso(kind, generators([0, 1, 2]), shape)
    assert torso.features == features
    assert torso(inputs(kind, shape, 3, 5)).shape == (3, 5, features)
    assert make_torso("mlp", generators([0]), shape, hidden=32)(inputs(kind, shape, 1, 2)).shape == (1, 2, 32)


@pytest.mark.parametrize(("kind", "shape", "rows"), CASES)
def test_trial_of_a_batch_equals_the_batch_of_one_bit_for_bit(kind, shape, rows):
    seeds = [3, 11, 5, 8, 2]
    batch = make_torso(kind, generators(seeds), shape)
    buffer = ParameterBuffer(batch)
    x = inputs(kind, shape, len(seeds), rows)
    y = batch(x)
    # different losses per trial, so that the gradients differ between trials
    weights = torch.arange(1, len(seeds) + 1, dtype=torch.float32)[:, None, None]
    (y.square() * weights).sum().backward()
    grads = buffer.grad()
    for k, seed in enumerate(seeds):
        alone = make_torso(kind, generators([seed]), shape)
        alone_buffer = ParameterBuffer(alone)
        assert torch.equal(alone_buffer.data[0], buffer.data[k]), "initialisation"
        y_alone = alone(x[k : k + 1])
        assert torch.equal(y_alone[0], y[k]), f"forward, trial {k}"
        (y_alone.square() * weights[k]).sum().backward()
        assert torch.equal(alone_buffer.grad()[0], grads[k]), f"gradient, trial {k}"


@pytest.mark.parametrize(("kind", "shape", "rows"), CASES)
def test_a_trials_loss_moves_only_its_own_parameters(kind, shape, rows):
    batch = make_torso(kind, generators(range(4)), shape)
    buffer = ParameterBuffer(batch)
    batch(inputs(kind, shape, 4, rows))[2].sum().backward()
    grads = buffer.grad()
    assert grads[2].abs().sum() > 0
    others = torch.cat([grads[:2], grads[3:]])
    assert torch.count_nonzero(others) == 0
    for p in buffer.params:  # every parameter of trial 2 is reached (no dead layer)
        assert p.grad[2].abs().sum() > 0


def reference_forward(kind, state, x):
    """One trial's torso from its state dict with torch.nn.functional only (no safevar code)."""
    keys = sorted({int(k.split(".")[0]) for k in state})
    weights = [(state[f"{i}.weight"], state[f"{i}.bias"]) for i in keys]
    if kind == "mlp":
        h = x.flatten(1)
        for w, b in weights:
            h = torch.tanh(F.linear(h, w, b))
        return h
    h = x / 255.0 if kind == "nature" else x
    specs = NATURE_SPECS if kind == "nature" else [(3, 1)]
    for (w, b), (kernel, stride) in zip(weights[:-1], specs, strict=True):
        assert w.shape[2:] == (kernel, kernel)
        h = F.relu(F.conv2d(h, w, b, stride=stride))
    w, b = weights[-1]
    return F.relu(F.linear(h.flatten(1), w, b))


@pytest.mark.parametrize(("kind", "shape", "rows"), CASES)
def test_per_trial_state_dicts_are_torch_layout(kind, shape, rows):
    batch = make_torso(kind, generators([4, 9, 1]), shape)
    buffer = ParameterBuffer(batch)
    x = inputs(kind, shape, 3, rows)
    y = batch(x)
    plain = plain_torso(kind, shape)
    for k in range(3):
        state = buffer.trial_state(k)
        torch.testing.assert_close(reference_forward(kind, state, x[k]), y[k], rtol=1e-5, atol=1e-4)
        plain.load_state_dict(state)
        torch.testing.assert_close(plain(x[k]), y[k], rtol=1e-5, atol=1e-4)
        other = make_torso(kind, generators([0]), shape)
        other_buffer = ParameterBuffer(other)
        other_buffer.load_trial_state(0, state)  # and back into a batch: the same trial
        assert torch.equal(other(x[k : k + 1])[0], y[k])


@pytest.mark.parametrize(("kind", "shape"), [("minatar", (4, 10, 10)), ("nature", (4, 84, 84))])
def test_initialisation_is_orthogonal_with_gain_sqrt2_and_zero_bias(kind, shape):
    buffer = ParameterBuffer(make_torso(kind, generators([7, 8]), shape))
    for k in range(2):
        for name, tensor in buffer.trial_state(k).items():
            if name.endswith("bias"):
                assert torch.count_nonzero(tensor) == 0
                continue
            w = tensor.reshape(tensor.shape[0], -1)  # [out, fan_in]; out <= fan_in in every layer here
            torch.testing.assert_close(w @ w.T, 2.0 * torch.eye(w.shape[0]), atol=1e-4, rtol=0)
    first = buffer.trial_state(0)
    second = buffer.trial_state(1)
    assert not torch.equal(first[next(iter(first))], second[next(iter(second))])


def test_bad_arguments_are_value_errors():
    with pytest.raises(ValueError, match="unknown torso 'resnet'"):
        make_torso("resnet", generators([0]), (4, 10, 10))
    with pytest.raises(ValueError, match=r"needs \[C, H, W\]"):
        make_torso("minatar", generators([0]), (100,))
    with pytest.raises(ValueError, match="too small"):
        make_torso("nature", generators([0]), (4, 20, 20))
    with pytest.raises(ValueError, match="at least one generator"):
        make_torso("mlp", [], (4,))
    assert TORSO_KINDS == ("mlp", "minatar", "nature")
    assert math.prod((3, 13, 13)) == make_torso("mlp", generators([0]), (3, 13, 13))[1].weight.shape[1]


@pytest.mark.parametrize(
    "shape, kernel, stride", [((4, 10, 10), 3, 1), ((3, 12, 9), 4, 2), ((2, 20, 20), 8, 4)]
)
def test_im2col_is_unfolds_windows_and_reuses_them_only_for_an_unchanged_live_input(shape, kernel, stride):
    import gc

    from safevar.deep import torsos

    obs = torch.rand(2, 5, *shape, generator=torch.Generator().manual_seed(3))
    x = obs.permute(0, 1, 3, 4, 2)  # channels last, as ChannelsLast gives it: a view of obs
    out_h, out_w = (shape[1] - kernel) // stride + 1, (shape[2] - kernel) // stride + 1
    # nn.Conv2d's window order (C, kh, kw), independently of im2col: F.unfold on channels-first input
    windows = F.unfold(obs.reshape(10, *shape), kernel, stride=stride)  # [10, C * kh * kw, L]
    expected = windows.transpose(1, 2).reshape(2, 5 * out_h * out_w, shape[0] * kernel * kernel)
    patches = im2col(x, kernel, kernel, stride)
    assert torch.equal(patches, expected) and patches.is_contiguous()
    # another view of the same observations (the next torso's ChannelsLast): the kept patches
    assert im2col(obs.permute(0, 1, 3, 4, 2), kernel, kernel, stride) is patches
    assert im2col(x.clone(), kernel, kernel, stride) is not patches  # other memory: cut afresh
    assert torch.equal(im2col(x, kernel, kernel, stride), expected)  # (x's patches kept again)
    obs.mul_(2.0)  # an in-place change bumps the version the views share: never the stale patches
    again = im2col(x, kernel, kernel, stride)
    assert torch.equal(again, 2.0 * expected)
    del obs, x, patches, again  # the input gone, its patches are not kept
    gc.collect()
    assert torsos._last_patches.slot[0] is None
    # an input with a gradient: never kept, and its gradient sums the windows
    leaf = torch.rand(2, 5, *shape).permute(0, 1, 3, 4, 2).detach().requires_grad_()
    im2col(leaf, kernel, kernel, stride).sum().backward()
    ones = torch.ones(10, shape[0] * kernel * kernel, out_h * out_w)
    counts = F.fold(ones, shape[1:], kernel, stride=stride).reshape(2, 5, *shape).permute(0, 1, 3, 4, 2)
    assert torch.equal(leaf.grad, counts)
    assert torsos._last_patches.slot[0] is None
