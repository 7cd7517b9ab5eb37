#!/usr/bin/env python3
"""Whether a network's last epoch fits the maps it was trained on.

    python3 docs/results/sdd13-context/train_maps.py SEMAPP DATA RUN [MAP ...]

SEMAPP is the `semapp` binary, DATA the imported dataset, RUN one training
run of a cross-validation (e.g. FOLDER/folds/stanford_coupa2/semapp-cnn31-poisson-ll).
For each MAP (default: the run's training maps) it predicts the whole map
with `semapp predict` three ways and prints KL(P||Q): the run's prior alone
(`--correction-weight 0`), its best epoch, and its last epoch (`--last`).

A network that overfits its training maps fits them better the longer it
trains (last below best). One whose last epoch is *worse* on its own
training maps, while its training loss fell, predicts differently from how
it trained: a train/predict mismatch (dropout switched off before batch
norms and max-pools), not memory. Standard library only.
"""
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path


def kl(semapp, data, run, scene, extra):
    with tempfile.TemporaryDirectory() as out:
        cmd = [semapp, "predict", "--run", str(run), "--data", str(data), "--scene", scene,
               "--out", out, *extra]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stderr.strip()}")
        m = re.search(r"KL\(P\|\|Q\)\s+([0-9.eE+-]+)", done.stdout + done.stderr)
        if not m:
            raise SystemExit(f"{' '.join(cmd)} printed no KL(P||Q):\n{done.stdout}")
        return float(m.group(1))


def main():
    if len(sys.argv) < 4:
        raise SystemExit(__doc__)
    semapp, data, run = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
    config = json.loads((run / "config.json").read_text())
    maps = sys.argv[4:] or config["train_scenes"]
    state = json.loads((run / "state.json").read_text())
    print(f"{run}: best epoch {state['best_epoch']}, last {state['epochs_done']}")
    print("| map | role | prior | best | last |")
    print("| --- | --- | --- | --- | --- |")
    for m in maps:
        role = ("train" if m in config["train_scenes"]
                else "val" if m in config["val_scenes"] else "test")
        row = [kl(semapp, data, run, m, e)
               for e in (["--correction-weight", "0"], [], ["--last"])]
        print(f"| {m.removeprefix('stanford_')} | {role} | "
              + " | ".join(f"{v:.3f}" for v in row) + " |")


if __name__ == "__main__":
    main()
