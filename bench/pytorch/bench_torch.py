#!/usr/bin/env python3
"""PyTorch side of semapp's benchmark (see docs/performance.md).

    python bench/pytorch/bench_torch.py --work DIR [--rows a,b] [--quick] [--threads 2]

`DIR` is the directory `bench_semapp` filled with the shared inputs
(annotations.txt, semantic_map.npy, gt_occupancy.npy, pred_occupancy.npy).
Prints one JSON object with the same row ids as the Rust side.

Rows:
* train_*: one optimisation step (forward, loss, backward, optimiser) at
  batch 32 of 13x64x64 crops; AdamW(0.9, 0.95, wd 0.3) for the ViTs,
  Adam(wd 4.58e-5) for the CNN, as semapp's recipes.
* infer_*: forward of a batch of 32 in eval mode under torch.inference_mode().
* predict_map_semapp2_tiny: sliding 64-cell windows at stride 16 over the
  13 x 100 x 200 map (40 windows, batches of 32), overlaps averaged,
  normalised to sum 1, as `Predictor::predict_map`.
* spatial_emd: POT `ot.emd2` with the cityblock ground distance (metres)
  between the two 100 x 200 grids. The dense 20,000 x 20,000 problem does
  not fit a network simplex in reasonable memory, so the mass common to both
  grids is left in place first (exact for any metric) and the transport
  runs from the cells with surplus to those with deficit.
* ground_truth: parse the SDD annotations (pandas), keep pedestrians that are
  not lost, box centres in metres, and build the occupancy grid (distinct
  tracks per 0.4 m cell along each segment, 4x4 box filter twice,
  reflect-101 border, normalised) with numpy. semapp's `build_priors` also
  builds dwell, stop and speed grids in the same call.
"""

import argparse
import json
import math
import os
import pathlib
import platform
import statistics
import time

import numpy as np
import torch

import models

BATCH, CHANNELS, CROP, PATCH = 32, 13, 64, 8
CELL_M, MPP, FPS, MAX_GAP_S = 0.4, 0.04, 30.0, 1.0


def time_runs(warmup, runs, f):
    for _ in range(warmup):
        f()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times), times


def row(id_, median, runs, **extra):
    return {"id": id_, "unit": "s", "median": median, "runs": runs, **extra}


def optimiser(kind, model):
    if kind == "semapp":
        return torch.optim.Adam(model.parameters(), lr=1.51e-4, weight_decay=4.58e-5)
    return torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.3)


def train_row(kind, preset, warmup, runs):
    torch.manual_seed(1)
    model = models.build(kind, preset).train()
    opt = optimiser(kind, model)
    x = torch.rand(BATCH, CHANNELS, CROP, CROP)
    y = torch.rand(BATCH, 1, CROP, CROP)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = models.loss(kind, model(x), y)
        loss.backward()
        opt.step()

    med, times = time_runs(warmup, runs, step)
    return row(f"train_{kind}_{preset}", med, times, params=models.count_params(model))


def infer_row(kind, preset, warmup, runs):
    torch.manual_seed(2)
    model = models.build(kind, preset).eval()
    x = torch.rand(BATCH, CHANNELS, CROP, CROP)

    def f():
        with torch.inference_mode():
            model(x).numpy()

    med, times = time_runs(warmup, runs, f)
    return row(f"infer_{kind}_{preset}", med, times, crops_per_s=BATCH / med)


def axis_starts(n, size, stride):
    if n <= size:
        return [0]
    last = n - size
    v = list(range(0, last + 1, stride))
    if v[-1] != last:
        v.append(last)
    return v


def predict_map(model, sem, size=CROP, stride=CROP // 4, batch=BATCH):
    c, h, w = sem.shape
    windows = [(r, k) for r in axis_starts(h, size, stride) for k in axis_starts(w, size, stride)]
    acc = np.zeros((h, w), np.float64)
    cnt = np.zeros((h, w), np.uint32)
    with torch.inference_mode():
        # As few batches as `batch` allows, all but the last of one size, as
        # semapp's predict_map does (40 windows at batch 32: 20 + 20).
        step = math.ceil(len(windows) / math.ceil(len(windows) / batch))
        for i in range(0, len(windows), step):
            chunk = windows[i:i + step]
            x = torch.from_numpy(np.stack([sem[:, r:r + size, k:k + size] for r, k in chunk]))
            out = model(x).numpy()
            for (r, k), p in zip(chunk, out):
                acc[r:r + size, k:k + size] += p[0]
                cnt[r:r + size, k:k + size] += 1
    mean = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
    return mean / mean.sum(), len(windows)


def predict_row(work, warmup, runs):
    torch.manual_seed(3)
    model = models.build("semapp2", "tiny").eval()
    sem = np.load(work / "semantic_map.npy")
    out = {}

    def f():
        out["grid"], out["windows"] = predict_map(model, sem)

    med, times = time_runs(warmup, runs, f)
    return row("predict_map_semapp2_tiny", med, times, windows=out["windows"],
               map=list(sem.shape[1:]))


def emd_cityblock(p, q, cell_m):
    import ot

    h, w = p.shape
    p = p.astype(np.float64).ravel()
    q = q.astype(np.float64).ravel()
    p, q = p / p.sum(), q / q.sum()
    d = p - q
    src, dst = np.flatnonzero(d > 0), np.flatnonzero(d < 0)
    a, b = d[src], -d[dst]
    b *= a.sum() / b.sum()
    rs, cs = np.divmod(src, w)
    rd, cd = np.divmod(dst, w)
    m = (np.abs(rs[:, None] - rd[None, :]) + np.abs(cs[:, None] - cd[None, :])) * cell_m
    return float(ot.emd2(a, b, m.astype(np.float64), numItermax=100_000_000)), len(src), len(dst)


def emd_row(work, warmup, runs):
    p = np.load(work / "gt_occupancy.npy")
    q = np.load(work / "pred_occupancy.npy")
    out = {}

    def f():
        out["v"], out["src"], out["dst"] = emd_cityblock(p, q, CELL_M)

    med, times = time_runs(warmup, runs, f)
    return row("spatial_emd", med, times, emd_m=out["v"], ground="cityblock",
               surplus_cells=out["src"], deficit_cells=out["dst"])


def box_smooth(g, size=4, passes=2):
    """semapp's BoxSmoothing: reflect-101 border, anchor alternating between passes."""
    for p in range(passes):
        before = size // 2 if p % 2 == 0 else size - 1 - size // 2
        after = size - 1 - before
        for axis in (1, 0):
            pad = [(0, 0), (0, 0)]
            pad[axis] = (before, after)
            x = np.pad(g, pad, mode="reflect")
            c = np.cumsum(x, axis=axis, dtype=np.float64)
            c = np.concatenate([np.zeros_like(np.take(c, [0], axis=axis)), c], axis=axis)
            n = g.shape[axis]
            g = (np.take(c, np.arange(size, size + n), axis=axis)
                 - np.take(c, np.arange(0, n), axis=axis)) / size
    return g


def ground_truth(path, w, h):
    import pandas as pd

    df = pd.read_csv(path, sep=" ", header=None,
                     names=["id", "xmin", "ymin", "xmax", "ymax", "frame", "lost", "occ", "gen",
                            "label"])
    df = df[(df["lost"] == 0) & (df["label"].str.lower() == "pedestrian")]
    df = df.sort_values(["id", "frame"], kind="stable")
    tid = df["id"].to_numpy()
    t = df["frame"].to_numpy() / FPS
    x = (df["xmin"].to_numpy() + df["xmax"].to_numpy()) / 2 * MPP / CELL_M
    y = (df["ymin"].to_numpy() + df["ymax"].to_numpy()) / 2 * MPP / CELL_M
    joined = (tid[1:] == tid[:-1]) & (t[1:] - t[:-1] <= MAX_GAP_S)
    # Points along every joined segment, at most 1/8 cell apart, plus every sample.
    seg = np.flatnonzero(joined)
    length = np.hypot(x[seg + 1] - x[seg], y[seg + 1] - y[seg])
    k = int(np.ceil(length.max() * 8)) + 1 if len(seg) else 1
    f = np.linspace(0.0, 1.0, k + 1)
    px = np.concatenate([x, (x[seg, None] + f * (x[seg + 1] - x[seg])[:, None]).ravel()])
    py = np.concatenate([y, (y[seg, None] + f * (y[seg + 1] - y[seg])[:, None]).ravel()])
    pt = np.concatenate([tid, np.repeat(tid[seg], k + 1)])
    c, r = np.floor(px).astype(np.int64), np.floor(py).astype(np.int64)
    inside = (c >= 0) & (r >= 0) & (c < w) & (r < h)
    cell = r[inside] * w + c[inside]
    pairs = np.unique(pt[inside] * (w * h) + cell)
    occ = np.bincount(pairs % (w * h), minlength=w * h).astype(np.float64).reshape(h, w)
    occ = box_smooth(occ)
    return occ / occ.sum(), len(tid)


def gt_row(work, warmup, runs):
    path = work / "annotations.txt"
    ref = np.load(work / "gt_occupancy.npy")
    out = {}

    def f():
        out["g"], out["n"] = ground_truth(path, ref.shape[1], ref.shape[0])

    med, times = time_runs(warmup, runs, f)
    diff = float(np.abs(out["g"] - ref).max())
    return row("ground_truth", med, times, bytes=os.path.getsize(path), samples=out["n"],
               max_abs_diff_vs_semapp=diff, max_value=float(ref.max()))


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=pathlib.Path, required=True)
    ap.add_argument("--rows")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    known = [f"{s}_{k}_{p}" for s in ("train", "infer") for k, p in
             (("semapp2", "tiny"), ("semapp2", "small"), ("semapp", "cnn31"))]
    known += ["predict_map_semapp2_tiny", "spatial_emd", "ground_truth"]
    unknown = [r for r in (args.rows or "").split(",") if r and r not in known]
    if unknown:
        ap.error(f"unknown rows {unknown} (rows: {', '.join(known)})")
    want = (lambda r: True) if not args.rows else (lambda r: r in args.rows.split(","))

    def reps(fast, slow=False):
        if args.quick:
            return 1, 2
        return (1, 3) if slow else (2, fast)

    rows = []

    def log(v):
        print(json.dumps(v), file=__import__("sys").stderr, flush=True)
        rows.append(v)

    for kind, preset, fast, slow in [("semapp2", "tiny", 7, False), ("semapp2", "small", 3, True),
                                     ("semapp", "cnn31", 3, True)]:
        if want(f"train_{kind}_{preset}"):
            log(train_row(kind, preset, *reps(fast, slow)))
    for kind, preset, fast, slow in [("semapp2", "tiny", 9, False), ("semapp2", "small", 5, False),
                                     ("semapp", "cnn31", 3, True)]:
        if want(f"infer_{kind}_{preset}"):
            log(infer_row(kind, preset, *reps(fast, slow)))
    if want("ground_truth"):
        log(gt_row(args.work, *reps(9)))
    if want("predict_map_semapp2_tiny"):
        log(predict_row(args.work, *reps(9)))
    if want("spatial_emd"):
        log(emd_row(args.work, *reps(3, True)))
    print(json.dumps({
        "side": "pytorch",
        "backend": f"torch {torch.__version__} CPU ({torch.backends.cpu.get_cpu_capability()})",
        "cpu": cpu_model(),
        "threads": torch.get_num_threads(),
        "rows": rows,
    }))


if __name__ == "__main__":
    main()
