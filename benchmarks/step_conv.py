"""The recurrence's step convolution: conv-bn-relu of cat([shared, prev], 1) (before) against
`futuredet.model._CatConvBN` (after: two convolutions of the weight's input halves, no
concatenated copy), forward + backward, side by side in one run, with the ratio.

    python -m benchmarks.step_conv [--batch 2] [--size 128] [--kernel 3] [--repeats 5]

Run from the repository root. The shapes default to the cpu preset's head grid (128 × 128
cells at batch 2; shared features 64 channels, the warped recurrent block 32 + 3): six step
convolutions per FutureDet step, each timed as one forward + backward with the two variants
interleaved.
"""

from __future__ import annotations

import argparse
import time

import torch

from futuredet.model import _CatConvBN, _conv_bn


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--kernel", type=int, default=3)
    ap.add_argument("--shared-channels", type=int, default=64)
    ap.add_argument("--prev-channels", type=int, default=35)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.manual_seed(0)
    ca, cb, n = args.shared_channels, args.prev_channels, args.size
    before = _conv_bn(ca + cb, ca, args.kernel)
    after = _CatConvBN(*_conv_bn(ca + cb, ca, args.kernel))
    after.load_state_dict(before.state_dict())
    a = torch.randn(args.batch, ca, n, n, requires_grad=True)
    b = torch.randn(args.batch, cb, n, n, requires_grad=True)
    g = torch.randn(args.batch, ca, n, n)
    runs = {"before (cat + conv)": lambda: before(torch.cat([a, b], 1)),
            "after (split conv)": lambda: after(a, b)}
    times: dict[str, list[float]] = {k: [] for k in runs}
    for rep in range(args.repeats + 1):  # the first round is a warm-up
        for name, fn in runs.items():
            t0 = time.perf_counter()
            fn().backward(g)
            if rep:
                times[name].append(time.perf_counter() - t0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"({args.batch}, {ca} + {cb}, {n}, {n}) → {ca} channels, {args.kernel} × "
          f"{args.kernel}, forward + backward, median of {args.repeats}")
    med = {k: sorted(v)[len(v) // 2] * 1e3 for k, v in times.items()}
    ref = med["before (cat + conv)"]
    for name, ms in med.items():
        print(f"{name:22s} {ms:8.1f} ms   × {ref / ms:.2f}")


if __name__ == "__main__":
    main()
