#!/usr/bin/env python3
"""Merges the per-row JSON of both sides into the side-by-side table.

    python bench/report.py WORK_DIR OUT_DIR

Reads WORK_DIR/semapp_*.json, torch_*.json, parity.json and meta.json (all
written by bench/run.sh), prints the table and writes OUT_DIR/latest.json
and OUT_DIR/latest.md. Standard library only.
"""

import json
import pathlib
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
    rows, meta = {}, {}
    for f in sorted(work.glob(f"{prefix}_*.json")):
        d = json.loads(f.read_text())
        meta = {k: v for k, v in d.items() if k != "rows"}
        for r in d["rows"]:
            rows[r["id"]] = r
    return rows, meta


def fmt_time(r):
    if r is None:
        return "n/a"
    t = r["median"]
    s = f"{t * 1e3:.1f} ms" if t < 1 else f"{t:.2f} s"
    if "crops_per_s" in r:
        s += f" ({r['crops_per_s']:.0f} crops/s)"
    return s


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
        r, t = rust.get(rid), torch.get(rid)
        ratio = r["median"] / t["median"] if r and t else None
        table.append({"id": rid, "label": label, "pytorch": t, "semapp": r, "ratio": ratio})
    lines = [
        f"semapp vs PyTorch, {meta.get('date', '?')}",
        f"CPU: {meta.get('cpu', rmeta.get('cpu', '?'))}, {meta.get('cores', '?')} cores "
        f"({meta.get('flags', '')}); threads: semapp {rmeta.get('threads', '?')}, "
        f"PyTorch {tmeta.get('threads', '?')}",
        f"semapp: {rmeta.get('backend', '?')}; PyTorch: {tmeta.get('backend', '?')}; "
        f"OMP_WAIT_POLICY={meta.get('omp_wait_policy', '?')}",
        f"load average before/after: {meta.get('load_before', '?')} / {meta.get('load_after', '?')}",
        "",
        "| row | PyTorch | semapp | semapp / PyTorch |",
        "| --- | ---: | ---: | ---: |",
    ]
    for e in table:
        r = e["ratio"]
        ratio = "n/a" if r is None else f"{r:.2f}" if r >= 0.1 else f"{r:.4f}"
        lines.append(f"| {e['label']} | {fmt_time(e['pytorch'])} | {fmt_time(e['semapp'])} | {ratio} |")
    lines.append("")
    lines.append("Ratio < 1: semapp is faster. Medians after warm-up; every run's time is in latest.json.")
    for p in parity:
        lines.append(
            f"Parity {p['model']}: max |burn - torch| = {p['max_abs_diff']:.2e} "
            f"(tolerance {p['tolerance']:g}) {'OK' if p['ok'] else 'FAIL'}"
        )
    if "ground_truth" in torch and "max_abs_diff_vs_semapp" in torch["ground_truth"]:
        g = torch["ground_truth"]
        lines.append(
            f"Ground truth: numpy occupancy vs semapp max abs diff {g['max_abs_diff_vs_semapp']:.2e} "
            f"(grid max {g['max_value']:.2e}); EMD values: semapp "
            f"{rust.get('spatial_emd', {}).get('emd_m', float('nan')):.6f} m, POT "
            f"{torch.get('spatial_emd', {}).get('emd_m', float('nan')):.6f} m"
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
