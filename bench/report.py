#!/usr/bin/env python3
"""Merges the per-row JSON of both sides into the side-by-side table.

    python bench/report.py WORK_DIR OUT_DIR

Reads WORK_DIR/semapp_*.json, torch_*.json (one file per row and round,
`semapp_r<round>_<row>.json`), parity.json and meta.json (all written by
bench/run.sh), prints the table and writes OUT_DIR/latest.json and
OUT_DIR/latest.md. With several rounds each side's time is the median of its
round medians and the ratio the median of the per-round ratios, with their
range. Standard library only.

bench/run.sh passes OUT_DIR = bench/results, so latest.* holds the last run
only. Keep a run worth keeping by copying both files into the folder of its
machine and date, bench/results/YYYY-MM-DD-<machine>/ (e.g.
2026-12-17-epyc-avx2/), as YYYY-MM-DD-<label>.{json,md}, with a line for it in
that folder's README.md (machine, command, time and goal-row ratios; a new
machine or date gets a new folder with such a README).
"""

import json
import pathlib
import re
import statistics
import sys

LABELS = [
    ("train_semapp2_tiny", "train step, semapp2 tiny (batch 32)"),
    ("train_semapp2_small", "train step, semapp2 small (batch 32)"),
    ("train_semapp_cnn31", "train step, semapp CNN-31 (batch 32)"),
    ("infer_semapp2_tiny", "inference, semapp2 tiny (batch 32)"),
    ("infer_semapp2_small", "inference, semapp2 small (batch 32)"),
    ("infer_semapp_cnn31", "inference, semapp CNN-31 (batch 32)"),
    ("predict_map_semapp2_tiny", "whole-map predict 100x200, semapp2 tiny"),
    ("spatial_emd", "spatial EMD 100x200 (L1, exact)"),
    ("ground_truth", "ground truth from 4 MB SDD annotations"),
]


def load_rows(work, prefix):
    """Rows by id, each a list of that row's results in round order."""
    rows, meta = {}, {}

    def round_of(f):
        m = re.match(rf"{prefix}_r(\d+)_", f.name)
        return int(m.group(1)) if m else 1

    for f in sorted(work.glob(f"{prefix}_*.json"), key=lambda f: (round_of(f), f.name)):
        d = json.loads(f.read_text())
        meta = {k: v for k, v in d.items() if k != "rows"}
        for r in d["rows"]:
            rows.setdefault(r["id"], []).append(r)
    return rows, meta


def combined(results):
    """One side's rounds of a row as one result: the first round's fields,
    the median of the round medians, and crops/s at that median."""
    if not results:
        return None
    r = dict(results[0])
    r["median"] = statistics.median(x["median"] for x in results)
    if "crops_per_s" in r:
        r["crops_per_s"] = results[0]["crops_per_s"] * results[0]["median"] / r["median"]
    if len(results) > 1:
        r["round_medians"] = [x["median"] for x in results]
    return r


def fmt_time(r):
    if r is None:
        return "n/a"
    t = r["median"]
    s = f"{t * 1e3:.1f} ms" if t < 1 else f"{t:.2f} s"
    if "crops_per_s" in r:
        s += f" ({r['crops_per_s']:.0f} crops/s)"
    return s


def fmt_rate(torch_row, rust_row):
    """Both sides' rate over the products' FLOP count that semapp's side
    reports for the ViT rows (the same model, so the same count)."""
    gflop = (rust_row or {}).get("gflop")
    if not gflop or not torch_row:
        return ""
    return f"{gflop / torch_row['median']:.0f} / {gflop / rust_row['median']:.0f}"


def peak_line(meta):
    """The machine's multiply-add peak before and after the rounds (fma_peak)."""
    def fmt(p):
        if not p or not p.get("isa"):
            return "?"
        return (f"{p['all_threads']['median']:.0f} on {p['threads']} threads, "
                f"{p['one_thread']['median']:.0f} on 1 ({p['isa']})")
    return (f"FMA peak, GFLOP/s (register-only loops, median of 7) before/after: "
            f"{fmt(meta.get('fma_peak_before'))} / {fmt(meta.get('fma_peak_after'))}")


def main():
    work, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    rust, rmeta = load_rows(work, "semapp")
    torch, tmeta = load_rows(work, "torch")
    parity = json.loads((work / "parity.json").read_text()) if (work / "parity.json").exists() else []
    meta = json.loads((work / "meta.json").read_text()) if (work / "meta.json").exists() else {}
    table = []
    for rid, label in LABELS:
        if rid not in rust and rid not in torch:
            continue
        rs, ts = rust.get(rid, []), torch.get(rid, [])
        ratios = [a["median"] / b["median"] for a, b in zip(rs, ts)]
        table.append({
            "id": rid, "label": label, "pytorch": combined(ts), "semapp": combined(rs),
            "ratio": statistics.median(ratios) if ratios else None,
            "round_ratios": ratios,
        })
    lines = [
        f"semapp vs PyTorch, {meta.get('date', '?')}",
        f"CPU: {meta.get('cpu', rmeta.get('cpu', '?'))}, {meta.get('cores', '?')} cores "
        f"({meta.get('flags', '')}); threads: semapp {rmeta.get('threads', '?')}, "
        f"PyTorch {tmeta.get('threads', '?')}",
        f"semapp: {rmeta.get('backend', '?')}; PyTorch: {tmeta.get('backend', '?')}; "
        f"OMP_WAIT_POLICY={meta.get('omp_wait_policy', '?')}",
        f"load average before/after: {meta.get('load_before', '?')} / {meta.get('load_after', '?')}",
        peak_line(meta),
        "",
        "| row | PyTorch | semapp | semapp / PyTorch | GFLOP/s, PyTorch / semapp |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    for e in table:
        r = e["ratio"]
        fmt = lambda v: f"{v:.2f}" if v >= 0.1 else f"{v:.4f}"
        ratio = "n/a" if r is None else fmt(r)
        if len(e["round_ratios"]) > 1:
            lo, hi = min(e["round_ratios"]), max(e["round_ratios"])
            ratio += f" ({fmt(lo)}-{fmt(hi)}, {len(e['round_ratios'])} rounds)"
        lines.append(
            f"| {e['label']} | {fmt_time(e['pytorch'])} | {fmt_time(e['semapp'])} | {ratio} "
            f"| {fmt_rate(e['pytorch'], e['semapp'])} |"
        )
    lines.append("")
    lines.append("Ratio < 1: semapp is faster. Medians after warm-up; every run's time is in latest.json.")
    lines.append(
        "GFLOP/s: the ViT's matrix and attention products (2 per multiply-add; a training step counts "
        "forward, input and weight gradients) over each side's median time."
    )
    if meta.get("rounds", 1) > 1:
        lines.append(
            f"{meta['rounds']} rounds, each running every row on both sides in turn: times are the "
            "medians of the round medians, ratios the median (range) of the per-round ratios."
        )
    for p in parity:
        lines.append(
            f"Parity {p['model']}: max |burn - torch| = {p['max_abs_diff']:.2e} "
            f"(tolerance {p['tolerance']:g}) {'OK' if p['ok'] else 'FAIL'}"
        )
    first = lambda rows, rid: rows.get(rid, [{}])[0]
    if "max_abs_diff_vs_semapp" in first(torch, "ground_truth"):
        g = first(torch, "ground_truth")
        lines.append(
            f"Ground truth: numpy occupancy vs semapp max abs diff {g['max_abs_diff_vs_semapp']:.2e} "
            f"(grid max {g['max_value']:.2e}); EMD values: semapp "
            f"{first(rust, 'spatial_emd').get('emd_m', float('nan')):.6f} m, POT "
            f"{first(torch, 'spatial_emd').get('emd_m', float('nan')):.6f} m"
        )
    text = "\n".join(lines)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "latest.md").write_text(text + "\n")
    (out / "latest.json").write_text(json.dumps(
        {"meta": meta, "semapp": rmeta, "pytorch": tmeta, "rows": table, "parity": parity},
        indent=1) + "\n")


if __name__ == "__main__":
    main()
