#!/usr/bin/env python3
"""Paired comparison of one method in two cross-validation reports, map by map.

    python3 compare.py FOLDER_A METHOD_A FOLDER_B METHOD_B

Prints both mean KL(P||Q), the maps where B is lower, and the two-sided
exact Wilcoxon signed-rank p-value (table.py's). Standard library only.
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from table import diff, signed_rank_p  # noqa: E402


def kl(folder, method):
    report = json.loads((Path(folder) / "report.json").read_text())
    return {r["test"]: r["metrics"]["kl"] for r in report["per_map"] if r["method"] == method}


def main():
    fa, ma, fb, mb = sys.argv[1:5]
    a, b = kl(fa, ma), kl(fb, mb)
    maps = sorted(set(a) & set(b))
    d = [diff(a[m], b[m]) for m in maps]
    mean = lambda xs: sum(xs) / len(xs)
    print("%s %s %.4f | %s %s %.4f | B lower on %d/%d (p %.3g)" % (
        fa, ma, mean([a[m] for m in maps]), fb, mb, mean([b[m] for m in maps]),
        sum(x > 0 for x in d), len(d), signed_rank_p(d)))


if __name__ == "__main__":
    main()
