#!/usr/bin/env python3
"""How far a prior that knows only the classes can go on each test map.

    python3 docs/results/sdd13-context/oracle.py DATA FOLDER [METHOD ...]

DATA is the imported dataset (`semapp import semapp2 ... --out DATA`),
FOLDER a cross-validation's results folder (its report.json). For every
test map of the report: KL(P||Q) of the *oracle class prior*, the class
prior fitted on the test map's own ground truth (each exclusive class's
mean density there, spread by the map's class fractions, as
`class-prior` spreads the training maps' densities), beside the report's
class prior and METHODs (default: log-linear and every network).

The oracle reads the test map's ground truth: it is a bound, not a method.
No prior that assigns one density per class can have a lower KL on that
map, so the class prior's distance to it is what knowing each class's
density on the test map would gain, and a method below it has learnt
where people walk *within* classes. Standard library only.
"""
import json
import math
import sys
import tomllib
from array import array
from pathlib import Path


def read_npy(path):
    """(shape, float32 values) of a little-endian f4 C-order .npy file."""
    raw = Path(path).read_bytes()
    if raw[:6] != b"\x93NUMPY":
        raise SystemExit(f"{path}: not a .npy file")
    major = raw[6]
    hlen = int.from_bytes(raw[8:10] if major == 1 else raw[8:12], "little")
    start = (10 if major == 1 else 12) + hlen
    header = raw[(10 if major == 1 else 12):start].decode("latin1")
    if "'<f4'" not in header or "'fortran_order': False" not in header:
        raise SystemExit(f"{path}: expected little-endian float32 in C order ({header.strip()})")
    shape = tuple(int(x) for x in header.split("(")[1].split(")")[0].split(",") if x.strip())
    values = array("f")
    values.frombytes(raw[start:])
    return shape, values


def kl(p, q, eps=1e-12):
    """KL(P||Q) as the project scores it: both normalised, zeros of Q
    replaced by eps, cells where P is 0 contribute nothing."""
    sp, sq = sum(p), sum(q)
    return sum(a / sp * math.log((a / sp) / max(b / sq, eps)) for a, b in zip(p, q) if a > 0)


def oracle_class_prior(scene_dir):
    meta = tomllib.loads((scene_dir / "scene.toml").read_text())
    kinds = [c["kind"] for c in meta["class_set"]["channels"]]
    (c, h, w), sem = read_npy(scene_dir / "semantics.npy")
    _, truth = read_npy(scene_dir / "occupancy.npy")
    n = h * w
    q = [0.0] * n
    for k in range(c):
        if kinds[k] != "exclusive":
            continue
        f = sem[k * n:(k + 1) * n]
        area = sum(f)
        if area <= 0:
            continue
        density = sum(a * b for a, b in zip(f, truth)) / area
        for i in range(n):
            q[i] += f[i] * density
    return kl(truth, q)


def main():
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    data, folder = Path(sys.argv[1]), Path(sys.argv[2])
    report = json.loads((folder / "report.json").read_text())
    kl_of = {}
    for r in report["per_map"]:
        kl_of.setdefault(r["test"], {})[r["method"]] = r["metrics"]["kl"]
    methods = sys.argv[3:] or ["log-linear"] + [
        s["method"] for s in report["summary"] if s["method"] not in ("uniform", "class-prior", "log-linear")
    ]
    cols = ["oracle class prior", "class-prior"] + methods
    print("| map | " + " | ".join(cols) + " |")
    print("| --- |" + " --- |" * len(cols))
    sums = [0.0] * len(cols)
    maps = sorted(kl_of)
    for t in maps:
        row = [oracle_class_prior(data / t)] + [kl_of[t].get(m, float("nan")) for m in cols[1:]]
        sums = [a + b for a, b in zip(sums, row)]
        print("| %s | %s |" % (t.replace("stanford_", ""), " | ".join("%.3f" % v for v in row)))
    print("| mean | %s |" % " | ".join("%.3f" % (v / len(maps)) for v in sums))


if __name__ == "__main__":
    main()
