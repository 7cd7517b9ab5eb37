#!/usr/bin/env python3
"""PyTorch's (MKL's) matrix products at semapp2 tiny's (or small's) forward shapes.

The counterpart of the forward rows of
`bench/src/bin/gemm_shapes.rs`: GFLOP/s of `a @ b` with a
`[m, k]` and b `[k, n]`, median and best of `--runs` products, on 1 and on
`--threads` threads.

    OMP_WAIT_POLICY=PASSIVE bench/.venv/bin/python bench/pytorch/gemm_shapes.py [--preset small]
"""

import argparse
import time

import torch

SHAPES = [
    ("qkv part, forward", 2080, 192, 192),
    ("fc1, forward", 2080, 768, 192),
    ("fc2, forward", 2080, 192, 768),
    ("patch embedding", 2048, 192, 832),
]

# semapp2 small: encoder 384 wide, decoder 512 (gemm_shapes.rs SMALL).
SMALL = [
    ("qkv, forward", 2080, 1152, 384),
    ("proj, forward", 2080, 384, 384),
    ("fc1, forward", 2080, 1536, 384),
    ("fc2, forward", 2080, 384, 1536),
    ("dec qkv, forward", 2080, 1536, 512),
    ("dec proj, forward", 2080, 512, 512),
    ("dec fc1, forward", 2080, 2048, 512),
    ("dec fc2, forward", 2080, 512, 2048),
    ("dec pred, forward", 2080, 192, 512),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=160)
    ap.add_argument("--preset", choices=["tiny", "small"], default="tiny")
    args = ap.parse_args()
    shapes = SMALL if args.preset == "small" else SHAPES
    print(f"{'shape':20} {'m':>5} {'n':>4} {'k':>5} {'threads':>7} {'median':>8} {'best':>8}")
    for threads in (1, args.threads):
        torch.set_num_threads(threads)
        for name, m, n, k in shapes:
            a, b = torch.randn(m, k), torch.randn(k, n)
            a @ b
            times = []
            for _ in range(args.runs):
                t = time.perf_counter()
                a @ b
                times.append(time.perf_counter() - t)
            times.sort()
            rate = lambda s: 2 * m * n * k / s / 1e9
            print(f"{name:20} {m:5} {n:4} {k:5} {threads:7} "
                  f"{rate(times[len(times) // 2]):8.1f} {rate(times[0]):8.1f}")


if __name__ == "__main__":
    main()
