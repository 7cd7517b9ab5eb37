"""Class prior, 13 against 9 classes, paired over the test maps.

    bench/.venv/bin/python docs/results/sdd-baselines/compare_class_sets.py

Reads the committed report.json files; needs scipy (bench/.venv has it).
"""
import json
from pathlib import Path

from scipy.stats import wilcoxon

HERE = Path(__file__).parent
for target, key in [("occupancy", "kl"), ("stops", "kl"), ("speed", "speed_mae_mps")]:
    values = {}
    for data in ["sdd9", "sdd13"]:
        report = json.loads((HERE / target / data / "report.json").read_text())
        values[data] = {r["test"]: r["metrics"][key] for r in report["per_map"]
                        if r["method"] == "class-prior"}
    maps = sorted(values["sdd9"])
    a = [values["sdd9"][m] for m in maps]
    b = [values["sdd13"][m] for m in maps]
    better13 = sum(y < x for x, y in zip(a, b))
    print(f"{target}: {key} lower with 13 classes on {better13} of {len(maps)} maps, "
          f"Wilcoxon p = {wilcoxon(a, b).pvalue:.4f}")
