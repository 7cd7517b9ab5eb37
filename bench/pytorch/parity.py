#!/usr/bin/env python3
"""Numerical parity between semapp (burn) and the PyTorch reference.

`bench_semapp --export-parity --work DIR` writes, per model, every tensor of a
seeded network (burn parameter paths, `.npy`), the same weights as
`weights.safetensors` (`semapp weights export`'s format), an input batch and
the network's output in validation mode. This script loads the weights into
`models.py` both ways, runs the same input in eval mode and checks the
largest absolute differences against a tolerance (default 1e-4). Exit
status 1 on failure.

    python bench/pytorch/parity.py DIR/parity [--tol 1e-4] [--json out.json]
"""

import argparse
import json
import pathlib
import sys

import numpy as np
import torch

import models


def check(d: pathlib.Path, tol: float):
    manifest = json.loads((d / "manifest.json").read_text())
    tensors = {n: np.load(d / f"{n}.npy") for n in manifest["tensors"]}
    model = models.build(manifest["kind"], manifest["preset"])
    models.load_burn_params(model, tensors)
    model.eval()
    x = torch.from_numpy(np.load(d / "input.npy"))
    want = np.load(d / "output.npy")
    with torch.no_grad():
        got = model(x).numpy()
    diff = float(np.abs(got - want).max())
    # The same weights through `semapp weights export`'s file format.
    st = models.build(manifest["kind"], manifest["preset"])
    models.load_safetensors(st, d / "weights.safetensors")
    st.eval()
    with torch.no_grad():
        st_diff = float(np.abs(st(x).numpy() - want).max())
    return {
        "model": f"{manifest['kind']} {manifest['preset']}",
        "tensors": len(tensors),
        "params": int(models.count_params(model)),
        "output_shape": list(want.shape),
        "max_abs_diff": diff,
        "safetensors_max_abs_diff": st_diff,
        "tolerance": tol,
        "ok": bool(diff < tol and st_diff < tol and got.shape == want.shape),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", type=pathlib.Path)
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args()
    torch.set_num_threads(2)
    results = [check(d, args.tol) for d in sorted(args.dir.iterdir()) if (d / "manifest.json").exists()]
    for r in results:
        status = "OK" if r["ok"] else "FAIL"
        print(f"parity {r['model']:<16} {r['params']:>9} params  max |burn - torch| = "
              f"{r['max_abs_diff']:.3e}, from safetensors {r['safetensors_max_abs_diff']:.3e}  "
              f"(tol {r['tolerance']:g})  {status}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    if not results or not all(r["ok"] for r in results):
        sys.exit(1)


if __name__ == "__main__":
    main()
