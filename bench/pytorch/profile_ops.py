#!/usr/bin/env python3
"""PyTorch timings of the ops of a semapp2-tiny forward, at the model's shapes.

The counterpart of `bench/src/bin/profile_ops.rs` (same op
list, same JSON lines): forward under inference_mode, and forward + backward
of the sum w.r.t. the inputs.

    python bench/pytorch/profile_ops.py [--threads 2] [--runs 15]
"""

import argparse
import json
import statistics
import time

import torch
import torch.nn.functional as F

B, N = 32, 65


def timed(runs, f):
    f()
    f()
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts)


def bench(name, count, runs, shapes, op):
    xs = [torch.randn(s) for s in shapes]

    def fwd():
        with torch.inference_mode():
            op(xs).numpy()

    xa = [torch.randn(s, requires_grad=True) for s in shapes]

    def fwd_bwd():
        for x in xa:
            x.grad = None
        op(xa).sum().backward()

    print(json.dumps({"op": name, "count": count, "fwd_ms": timed(runs, fwd),
                      "fwd_bwd_ms": timed(runs, fwd_bwd)}), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=15)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    r = a.runs
    for name, count, d_in, d_out in [
        ("linear 192->576 (qkv)", 6, 192, 576),
        ("linear 192->192 (proj)", 6, 192, 192),
        ("linear 192->768 (fc1)", 6, 192, 768),
        ("linear 768->192 (fc2)", 6, 768, 192),
        ("linear 128->384 (dec qkv)", 2, 128, 384),
        ("linear 128->512 (dec fc1)", 2, 128, 512),
        ("linear 512->128 (dec fc2)", 2, 512, 128),
    ]:
        w, b = torch.randn(d_out, d_in), torch.randn(d_out)
        bench(name, count, r, [(B, N, d_in)], lambda x, w=w, b=b: F.linear(x[0], w, b))
    for name, count, h, hd in [("attention 3 heads x 64", 6, 3, 64),
                               ("attention 4 heads x 32 (dec)", 2, 4, 32)]:
        s = (B, h, N, hd)
        bench(name, count, r, [s, s, s], lambda x: F.scaled_dot_product_attention(*x))
    g = torch.randn(192)
    bench("layer_norm 192", 13, r, [(B, N, 192)],
          lambda x: F.layer_norm(x[0], (192,), g, torch.zeros(192), 1e-6))
    bench("gelu [32,65,768]", 6, r, [(B, N, 768)], lambda x: F.gelu(x[0]))
    bench("gelu, semapp's flex kernel", 6, r, [(B, N, 768)], lambda x: F.gelu(x[0]))
    bench("add [32,65,192]", 12, r, [(B, N, 192), (B, N, 192)], lambda x: x[0] + x[1])

    def split(x):
        qkv = x[0].reshape(B, N, 3, 3, 64).permute(2, 0, 3, 1, 4)
        return torch.cat([qkv[0], qkv[1], qkv[2]], 0)

    bench("qkv split: reshape+permute+narrow x3", 6, r, [(B, N, 576)], split)
    bench("heads merge: swap_dims+reshape", 6, r, [(B, 3, N, 64)],
          lambda x: x[0].transpose(1, 2).reshape(B, N, 192))
    wc = torch.randn(192, 13, 8, 8)
    bench("patch_embed conv 13->192 k8 s8", 1, r, [(B, 13, 64, 64)],
          lambda x: F.conv2d(x[0], wc, stride=8))
    bench("unpatchify + sigmoid", 1, r, [(B, 64, 64)],
          lambda x: torch.sigmoid(x[0].reshape(B, 8, 8, 8, 8, 1).permute(0, 5, 1, 3, 2, 4)
                                  .reshape(B, 1, 64, 64)))


if __name__ == "__main__":
    main()
