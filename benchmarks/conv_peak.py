"""How close FutureDet's head-resolution convolutions run to the cores' dense fp32 rate, and
whether exact rewrites of them (same function, other calls) are faster: side by side in one
run, printed as ratios.

    python -m benchmarks.conv_peak [--batch 2] [--size 128] [--repeats 5]

Run from the repository root, with nothing else running. The reference rate is a square
fp32 matrix product (`torch.mm`, 2048³: the BLAS's best case on these cores); each layer's
rate is its multiply-accumulates × 2 (forward) or × 6 (forward + backward: the input and
weight gradients each cost one forward) over its median time. Shapes are the cpu preset's
head grid (128 × 128 cells at batch 2) and the default network's channels
(`futuredet.config.ModelConfig`): the shared head conv 192 → 64, the step convolution's two
input halves 64 → 64 and 35 → 64, the per-step head conv 64 → 64, the recurrent block
64 → 32, all 3 × 3.

The rewrites, each against autograd's convolution backward on the same tensors:
- input gradient as a forward convolution with the flipped, transposed weight, and the
  weight gradient alone (`aten.convolution_backward` with only that output);
- the six steps' convolutions of the shared features (the step convolution's first half)
  as one 64 → 384 convolution;
- a step's head conv and recurrent block, which read the same features, as one 64 → 96.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F


def _interleaved_ms(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Median ms of each function, the functions run in turn within each round (so a change
    of the host's speed during the run moves them alike)."""
    for fn in fns:  # warm-up: oneDNN picks and caches its kernel on the first call
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, t in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
    return [sorted(t)[len(t) // 2] * 1e3 for t in times]


def _conv_fwd(x: torch.Tensor, w: torch.Tensor) -> Callable[[], object]:
    return lambda: F.conv2d(x, w, padding=w.shape[-1] // 2)


def _conv_fwd_bwd(x: torch.Tensor, w: torch.Tensor, g: torch.Tensor) -> Callable[[], object]:
    return lambda: torch.autograd.grad(F.conv2d(x, w, padding=w.shape[-1] // 2), (x, w), g)


def _conv_split_bwd(x: torch.Tensor, w: torch.Tensor, g: torch.Tensor) -> Callable[[], object]:
    p = w.shape[-1] // 2
    wt = w.detach().flip(2, 3).transpose(0, 1)

    def run() -> object:
        F.conv2d(x, w, padding=p)
        gx = F.conv2d(g, wt, padding=p)  # stride 1, 'same' padding: the input gradient
        gw = torch.ops.aten.convolution_backward(g, x, w, None, [1, 1], [p, p], [1, 1], False,
                                                 [0, 0], 1, [False, True, False])[1]
        return gx, gw
    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    torch.manual_seed(0)
    b, n, r = args.batch, args.size, args.repeats
    a = torch.randn(2048, 2048)
    mm_gflop = 2 * 2048 ** 3 / 1e9

    def mm() -> object:
        return a @ a

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {b}, "
          f"{n} × {n} cells, median of {r} interleaved rounds; % = of the fp32 matrix "
          f"product's rate (2048³, timed in the same rounds)")
    print(f"{'layer (3 × 3)':24s} {'mm GFLOP/s':>10s} {'fwd ms':>7s} {'%':>4s} "
          f"{'fwd+bwd ms':>10s} {'%':>4s} {'split bwd ms':>12s} {'×':>5s}")
    for name, cin, cout in (("shared head 192 → 64", 192, 64), ("step conv half 64 → 64", 64, 64),
                            ("step conv half 35 → 64", 35, 64), ("step head 64 → 64", 64, 64),
                            ("recurrent 64 → 32", 64, 32)):
        x = torch.randn(b, cin, n, n, requires_grad=True)
        w = (torch.randn(cout, cin, 3, 3) * 0.05).requires_grad_()
        g = torch.randn(b, cout, n, n)
        gflop = 2 * b * n * n * cin * cout * 9 / 1e9
        mm_ms, fwd, both, split = _interleaved_ms(
            [mm, _conv_fwd(x, w), _conv_fwd_bwd(x, w, g), _conv_split_bwd(x, w, g)], r)
        rate = mm_gflop / mm_ms * 1e3
        print(f"{name:24s} {rate:10.0f} {fwd:7.1f} {100 * gflop / fwd * 1e3 / rate:3.0f}% "
              f"{both:10.1f} {100 * 3 * gflop / both * 1e3 / rate:3.0f}% {split:12.1f} "
              f"{both / split:5.2f}")

    x = torch.randn(b, 64, n, n, requires_grad=True)
    ws = [(torch.randn(64, 64, 3, 3) * 0.05).requires_grad_() for _ in range(6)]
    w6 = torch.cat([w.detach() for w in ws]).requires_grad_()
    g6 = torch.randn(b, 384, n, n)
    wh = (torch.randn(64, 64, 3, 3) * 0.05).requires_grad_()
    wr = (torch.randn(32, 64, 3, 3) * 0.05).requires_grad_()
    w96 = torch.cat([wh.detach(), wr.detach()]).requires_grad_()
    g96 = torch.randn(b, 96, n, n)
    six, one, two, fused = _interleaved_ms([
        lambda: torch.autograd.grad([F.conv2d(x, w, padding=1) for w in ws], [x, *ws],
                                    list(g6.split(64, 1))),
        _conv_fwd_bwd(x, w6, g6),
        lambda: torch.autograd.grad([F.conv2d(x, wh, padding=1), F.conv2d(x, wr, padding=1)],
                                    [x, wh, wr], [g96[:, :64], g96[:, 64:]]),
        _conv_fwd_bwd(x, w96, g96)], r)
    print(f"fwd+bwd: six 64 → 64 of one input {six:6.1f} ms, as one 64 → 384 {one:6.1f} ms"
          f"   × {six / one:.2f}")
    print(f"fwd+bwd: 64 → 64 + 64 → 32        {two:6.1f} ms, as one 64 → 96  {fused:6.1f} ms"
          f"   × {two / fused:.2f}")


if __name__ == "__main__":
    main()
