#!/usr/bin/env python3
"""The paper's recipes under both protocols, from this folder's reports.

    python3 docs/results/sdd13-occupancy/table.py docs/results/sdd13-occupancy

Reads report.json (leave-one-map-out) and scene/report.json
(leave-one-scene-out) and prints two markdown tables: each method's mean
KL(P||Q) with its wins against the class prior (Wilcoxon p, from the
reports' pairwise tables), and KL per map. Standard library only.
"""
import json
import sys
from pathlib import Path

NAMES = {
    "semapp2-tiny": "semapp2 tiny (MSE, 5 epochs)",
    "mae-semapp2-tiny-m75": "MAE-semapp2 tiny, 75 % (MSE, 5 epochs)",
    "semapp-cnn31": "CNN-31 (BCE, 2 epochs)",
    "uniform": "uniform over walkable cells",
    "class-prior": "class prior",
}


def kl_by_map(report, method):
    return {r["test"]: r["metrics"]["kl"] for r in report["per_map"] if r["method"] == method}


def summary(report, method):
    row = next(s for s in report["summary"] if s["method"] == method)
    return f"{row['kl']['mean']:.3f} ± {row['kl']['std_population']:.3f}"


def against_class_prior(report, method):
    if method == "class-prior":
        return "-"
    for p in report["pairwise"]:
        if p["metric"] != "kl":
            continue
        if (p["a"], p["b"]) == (method, "class-prior"):
            wins = p["a_wins"]
        elif (p["a"], p["b"]) == ("class-prior", method):
            wins = p["b_wins"]
        else:
            continue
        return f"{wins}/{p['maps']} (p {p['wilcoxon_p']:.2g})"
    return "?"


def main():
    root = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent)
    lomo = json.loads((root / "report.json").read_text())
    loso = json.loads((root / "scene/report.json").read_text())
    methods = [m for m in NAMES if kl_by_map(lomo, m) or kl_by_map(loso, m)]
    print("| method | KL, map out | beats class prior | KL, scene out | beats class prior |")
    print("| --- | --- | --- | --- | --- |")
    for m in methods:
        print(f"| {NAMES[m]} | {summary(lomo, m)} | {against_class_prior(lomo, m)} "
              f"| {summary(loso, m)} | {against_class_prior(loso, m)} |")
    print()
    short = [m for m in methods if m != "uniform"]
    head = [f"map out: {m}" for m in short] + [f"scene out: {m}" for m in short]
    print("| map | " + " | ".join(head) + " |")
    print("| --- |" + " --- |" * len(head))
    maps = sorted(set(kl_by_map(lomo, "class-prior")) | set(kl_by_map(loso, "class-prior")))
    for t in maps:
        cells = []
        for report in (lomo, loso):
            for m in short:
                v = kl_by_map(report, m).get(t)
                cells.append("" if v is None else f"{v:.3f}")
        print(f"| {t.removeprefix('stanford_')} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
