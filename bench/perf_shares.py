#!/usr/bin/env python3
"""Shares of a `perf` profile by what the time was spent on.

    perf record -o run.data -e cpu-clock -F 300 --call-graph dwarf,16384 \
        target/release/bench_semapp --work /tmp/w --rows train_semapp2_tiny
    perf script -i run.data > run.txt
    bench/perf_shares.py run.txt [--skip SECONDS] [--top N]

Each sample goes to one bucket: gemm's micro-kernel; the rest of gemm
(packing its operands, its loops); page faults (first touches of fresh
buffers); the thread pool's waits; otherwise the innermost semapp module
(`models::gelu`, `models::attention`, `train::adamw`, ...; the shared
helpers in `models::extension` count for their caller) or flex op on its
stack. Samples of the set-up (weight initialisation, random inputs), which
the benchmark does not time, are left out, and with --skip S everything in
the first S seconds (the warm-up runs). Shares are of the samples kept.
"""
import argparse
import collections
import re
import sys

SETUP = ("burn_nn::initializer", "TensorData::random")
# Inlined intrinsics and std plumbing sit above the function that matters.
PLUMBING = ("core::", "<core::", "<f32", "<usize", "std::", "<std::")


def time_of(sample):
    """The sample's timestamp in seconds (perf script's header line), or None."""
    m = re.search(r" (\d+\.\d+):", sample.split("\n", 1)[0])
    return float(m.group(1)) if m else None


def frames_of(sample):
    """The symbol of each frame, innermost first, offsets stripped."""
    out = []
    for line in sample.split("\n")[1:]:
        parts = line.strip().split(" ", 1)
        if len(parts) == 2:
            out.append(re.sub(r"\+0x[0-9a-f]+$", "", parts[1].rsplit(" (", 1)[0]))
    return out


def bucket(frames):
    if "asm_exc_page_fault" in frames:
        return "page faults (fresh buffers)"
    # Kernel and libc frames have no Rust path; the first frame with one is
    # the code that called into them.
    native = frames[: next((i for i, f in enumerate(frames) if "::" in f), len(frames))]
    code = next((f for f in frames if not f.startswith(PLUMBING)), frames[0])
    if any("sched_yield" in f or "futex" in f for f in native) or code.startswith("rayon_core::sleep"):
        return "thread-pool waits"
    if "gemm_f32::microkernel" in code:
        return "gemm micro-kernel"
    if code.startswith(("gemm_common", "gemm_f32", "gemm::")):
        return "gemm packing and loops"
    for f in frames:
        m = re.search(r"semapp_core::(models|train)::(\w+)", f)
        if m and m.group(2) != "extension":
            return f"semapp {m.group(1)}::{m.group(2)}"
        m = re.search(r"burn_flex::ops::(\w+)::(\w+)", f)
        if m:
            return f"flex {m.group(1)}::{m.group(2)}"
    return "other: " + code[:60]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("script", help="output of `perf script` with call graphs")
    ap.add_argument("--top", type=int, default=15, help="buckets to print (default 15)")
    ap.add_argument("--skip", type=float, default=0.0, metavar="S",
                    help="leave out the first S seconds of the recording (set-up and warm-up runs, "
                         "whose first touches of memory fault pages in)")
    args = ap.parse_args()
    try:
        text = open(args.script, encoding="utf-8", errors="replace").read()
    except OSError as e:
        sys.exit(f"perf_shares: {e}")
    samples = [(time_of(s), s) for s in (s.strip() for s in text.split("\n\n")) if s]
    start = min((t for t, _ in samples if t is not None), default=0.0) + args.skip
    counts = collections.Counter()
    setup = 0
    for t, sample in samples:
        frames = frames_of(sample)
        if not frames:
            continue
        if any(s in f for f in frames for s in SETUP) or (t is not None and t < start):
            setup += 1
            continue
        counts[bucket(frames)] += 1
    total = sum(counts.values())
    if total == 0:
        sys.exit(f"perf_shares: no call-graph samples in {args.script} (record with --call-graph)")
    print(f"{total} samples ({setup} of set-up or before --skip left out)")
    shown = 0
    for name, n in counts.most_common(args.top):
        shown += n
        print(f"{100 * n / total:5.1f} %  {name}")
    print(f"{100 * (total - shown) / total:5.1f} %  the rest ({len(counts) - min(args.top, len(counts))} buckets)")


if __name__ == "__main__":
    main()
