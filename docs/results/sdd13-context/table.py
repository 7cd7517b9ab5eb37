#!/usr/bin/env python3
"""The headline table of this experiment from its two report.json files.

    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context

For each method: mean KL(P||Q) and information gain over the class prior
(KL(class prior) - KL(method), nats) under leave-one-map-out and
leave-one-scene-out, and the maps it wins against the class prior and the
log-linear model, with the two-sided Wilcoxon signed-rank p-value.
Standard library only.
"""
import json
import sys
from pathlib import Path


def load(folder):
    return json.loads((Path(folder) / "report.json").read_text())


def pair(report, a, b):
    """(wins of a over b, maps, p) from the report's pairwise rows."""
    for row in report["pairwise"]:
        if (row["a"], row["b"]) == (a, b):
            return row["a_wins"], row["maps"], row["wilcoxon_p"]
        if (row["a"], row["b"]) == (b, a):
            return row["b_wins"], row["maps"], row["wilcoxon_p"]
    return None


def cell(report, method, key):
    for s in report["summary"]:
        if s["method"] == method and key in s:
            return "%.3f ± %.3f" % (s[key]["mean"], s[key]["std_population"])
    return "-"


def versus(report, method, other):
    if method == other:
        return "-"
    p = pair(report, method, other)
    if p is None:
        return "-"
    wins, maps, pv = p
    return "%d/%d (p %s)" % (wins, maps, "-" if pv is None else "%.3g" % pv)


def main():
    root = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    reports = {"map": load(root / "map"), "scene": load(root / "scene")}
    methods = [s["method"] for s in reports["map"]["summary"]]
    print("| method | protocol | KL(P‖Q) | info gain (nats) | wins vs class prior | wins vs log-linear |")
    print("| --- | --- | --- | --- | --- | --- |")
    for m in methods:
        for proto, r in reports.items():
            print(
                "| %s | leave-one-%s-out | %s | %s | %s | %s |"
                % (
                    m,
                    proto,
                    cell(r, m, "kl"),
                    cell(r, m, "info_gain"),
                    versus(r, m, "class-prior"),
                    versus(r, m, "log-linear"),
                )
            )


if __name__ == "__main__":
    main()
