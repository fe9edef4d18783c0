"""Forward + backward time of one minibatch through the batched torsos (``safevar.deep.torsos``), K = 1 and K = 5.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_torsos.py [--rows 256] [--repeats 20] [--threads 1]

For each torso (``minatar`` on ``[4, 10, 10]``, ``nature`` on ``[4, 84, 84]``, ``mlp`` on ``[104]``) and each K:
the median over ``--repeats`` of ``torso(x).square().mean()`` forward and backward on ``x [K, rows, *obs]``, for

* **ours**: :func:`safevar.deep.torsos.make_torso` (im2col, :func:`safevar.deep.torsos.im2col`, and one
  ``baddbmm`` per convolution; trial k's numbers do not depend on K); each pass gets a fresh copy of the input, so
  im2col's reuse of the last input's patches never applies;
* **grouped**: the same network with each convolution as one grouped ``F.conv2d`` over ``[rows, K * C, H, W]``
  (``groups=K``), the obvious alternative, whose numbers for trial k depend on K on this CPU (last bits).

Printed side by side from one run: milliseconds per minibatch, per trial (ms / K), and ours / grouped. Then the
first convolution's patches alone, ``Tensor.unfold`` + reshape against stacked shifted slices (im2col's stride-1
path), for the MinAtar torso's 3 x 3 / 1 and the Nature CNN's 8 x 8 / 4. Then, for
the two CNN torsos, how far trial k's output in a batch of 5 is from the same trial alone (a batch of 1), for ours
and for the grouped convolution: the largest difference relative to the output's largest magnitude (0 means the
same bits).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import torch.nn.functional as F

import safevar.deep  # noqa: F401  (MKL_CBWR before the first matrix product)
from safevar.deep.torsos import BatchedConv2d, ChannelsLast, ConvFlatten, im2col, make_torso, unfold_patches

CASES = [("minatar", (4, 10, 10)), ("nature", (4, 84, 84)), ("mlp", (104,))]


class GroupedConv(torch.nn.Module):
    """The same parameters as a :class:`BatchedConv2d`, run as a grouped convolution on channels-first input."""

    def __init__(self, conv: BatchedConv2d) -> None:
        super().__init__()
        self.conv = conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [K, rows, C, H, W] -> [K, rows, out, H', W']
        trials, rows, channels, height, width = x.shape
        weight = self.conv.weight
        flat = x.transpose(0, 1).reshape(rows, trials * channels, height, width)
        y = F.conv2d(
            flat,
            weight.reshape(-1, *weight.shape[2:]),
            self.conv.bias.reshape(-1),
            stride=self.conv.stride,
            groups=trials,
        )
        return y.view(rows, trials, -1, *y.shape[2:]).transpose(0, 1)


def grouped_version(torso: torch.nn.Sequential) -> torch.nn.Sequential:
    layers = []
    for layer in torso:
        if isinstance(layer, BatchedConv2d):
            layers.append(GroupedConv(layer))
        elif isinstance(layer, ChannelsLast):
            continue
        elif isinstance(layer, ConvFlatten):
            layers.append(torch.nn.Flatten(2))
        else:
            layers.append(layer)
    return torch.nn.Sequential(*layers)


def time_one(net: torch.nn.Module, x: torch.Tensor, repeats: int) -> float:
    times = []
    for i in range(repeats + 2):
        fresh = x.clone()  # a new input each pass: im2col's patches of the last input are not reused
        start = time.perf_counter()
        net(fresh).square().mean().backward()
        if i >= 2:  # two warm-up passes
            times.append(time.perf_counter() - start)
        net.zero_grad(set_to_none=True)
    return statistics.median(times) * 1000


def time_patches(shape: tuple[int, ...], kernel: int, stride: int, trials: int, rows: int, repeats: int):
    """Median ms of a first convolution's patches: ``Tensor.unfold`` + reshape against shifted strided slices
    stacked (what :func:`im2col` does at stride 1), the same numbers."""
    x = torch.rand(trials, rows, *shape).permute(0, 1, 3, 4, 2)  # channels last, as ChannelsLast gives it
    size = im2col(x.clone(), kernel, kernel, stride).shape

    def unfold(y: torch.Tensor) -> torch.Tensor:
        return unfold_patches(y, kernel, kernel, stride, size)

    out_h, out_w = (shape[1] - kernel) // stride + 1, (shape[2] - kernel) // stride + 1
    h_end, w_end = stride * (out_h - 1) + 1, stride * (out_w - 1) + 1

    def slices(y: torch.Tensor) -> torch.Tensor:  # im2col's stride-1 path, at any stride
        spans = [
            y[:, :, i : i + h_end : stride, j : j + w_end : stride]
            for i in range(kernel)
            for j in range(kernel)
        ]
        return torch.stack(spans, -1).reshape(size)

    assert torch.equal(unfold(x), slices(x)) and torch.equal(
        unfold(x), im2col(x.clone(), kernel, kernel, stride)
    )
    out = []
    for make in (unfold, slices):
        times = []
        for i in range(repeats + 2):
            fresh = x.clone()
            start = time.perf_counter()
            make(fresh)
            if i >= 2:
                times.append(time.perf_counter() - start)
        out.append(statistics.median(times) * 1000)
    return out


def batch_dependence(kind: str, shape: tuple[int, ...], rows: int, grouped: bool) -> float:
    """max over k of max |y_k(K=5) - y_k(K=1)| / max |y_k(K=5)|."""
    trials = 5
    x = torch.rand(trials, rows, *shape, generator=torch.Generator().manual_seed(0))
    x = x * (255.0 if kind == "nature" else 1.0)

    def build(seeds: list[int]) -> torch.nn.Module:
        torso = make_torso(kind, [torch.Generator().manual_seed(s) for s in seeds], shape)
        return grouped_version(torso) if grouped else torso

    with torch.no_grad():
        batch = build(list(range(trials)))(x)
        worst = 0.0
        for k in range(trials):
            alone = build([k])(x[k : k + 1])[0]
            worst = max(worst, float((alone - batch[k]).abs().max() / batch[k].abs().max()))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", type=int, default=256, help="minibatch rows per trial")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (safevar trains with 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"rows {args.rows} per trial, {args.threads} torch thread(s), median of {args.repeats}")
    print(f"{'torso':8} {'K':>2} {'ours ms':>9} {'ms/trial':>9} {'grouped ms':>11} {'ours/grouped':>13}")
    for kind, shape in CASES:
        for trials in (1, 5):
            generators = [torch.Generator().manual_seed(k) for k in range(trials)]
            torso = make_torso(kind, generators, shape)
            x = torch.rand(trials, args.rows, *shape) * (255.0 if kind == "nature" else 1.0)
            ours = time_one(torso, x, args.repeats)
            if kind == "mlp":
                print(f"{kind:8} {trials:>2} {ours:9.2f} {ours / trials:9.2f} {'-':>11} {'-':>13}")
                continue
            grouped = time_one(grouped_version(torso), x, args.repeats)
            print(
                f"{kind:8} {trials:>2} {ours:9.2f} {ours / trials:9.2f} {grouped:11.2f} {ours / grouped:13.2f}"
            )
    print("a first convolution's patches (the same numbers): unfold + reshape against stacked slices, ms")
    for kind, shape, kernel, stride in (("minatar", (4, 10, 10), 3, 1), ("nature", (4, 84, 84), 8, 4)):
        for trials in (1, 5):
            unfold, slices = time_patches(shape, kernel, stride, trials, args.rows, args.repeats)
            print(
                f"{kind:8} {trials:>2} unfold {unfold:8.2f}  slices {slices:8.2f}  unfold/slices {unfold / slices:5.2f}"
            )
    print("trial k in a batch of 5 against the batch of 1 (relative difference; 0: the same bits)")
    for kind, shape in CASES[:2]:
        ours = batch_dependence(kind, shape, 64, grouped=False)
        grouped = batch_dependence(kind, shape, 64, grouped=True)
        print(f"{kind:8} ours {ours:.1e}  grouped {grouped:.1e}")


if __name__ == "__main__":
    main()
