#!/usr/bin/env python3
"""Writes the README's two tables from committed results, so they are never retyped.

    python3 docs/tables.py           # rewrite the blocks in README.md
    python3 docs/tables.py --check   # exit 1 if README.md is not what the results say (CI)

The results table comes from the leave-one-map-out and leave-one-scene-out
reports of docs/results/sdd13-context/ (new recipe and baselines, the same
with route flow from routes-map/ and routes-scene/, the networks on it with
a correction weight chosen on validation maps from shrink-map/ and
shrink-scene/, the 3-seed ensemble without siblings from ens-scene/, the
network retrained with its validation maps from refit-map/ and refit-scene/,
the network with a stops head from joint-map/ and joint-scene/,
MAE-semapp2 with the
new recipe from its mae-map/ and mae-scene/ folders, and CNN-31 with it
from cnn-recal-map/ and cnn-recal-scene/ where they exist) and the
paper-recipe networks of docs/results/sdd13-occupancy/ (leave-one-scene-out
from its scene/ folder); the benchmark table from bench/results/latest.json. Each goes between
its `<!-- name:begin -->` and `<!-- name:end -->` markers. Standard library only.
"""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONTEXT = ROOT / "docs/results/sdd13-context"
PAPER = ROOT / "docs/results/sdd13-occupancy"
BENCH = ROOT / "bench/results/latest.json"

NAMES = {
    "uniform": "uniform over walkable cells",
    "class-prior": "class prior",
    "log-linear": "log-linear model (multi-scale class context)",
    "semapp2-tiny-poisson-ll": "semapp2 tiny, Poisson loss, correcting the log-linear model",
    "semapp2-tiny-poisson-ll-tta-taper-ens3":
        "the same, 3 seeds averaged, test-time symmetries, tapered windows",
    "mae-semapp2-tiny-m75-poisson-ll": "MAE-semapp2 tiny, Poisson loss, on the log-linear model",
    "semapp2-tiny": "semapp2 tiny, the paper's loss (MSE), 5 epochs",
    "mae-semapp2-tiny-m75": "MAE-semapp2 tiny (75 % masked), the paper's loss, 5 epochs",
    "semapp-cnn31": "CNN-31, the paper's loss (BCE), 2 epochs",
}

# In joint-map/ (and joint-scene/): the network on the route-flow prior with
# a second head learning stops, its best epoch by both heads' validation KL.
JOINT = ("semapp2-tiny-poisson-ll-also-stops",
         "semapp2 tiny on the route-flow prior, also learning stops (`@also=stops`), best epoch by both heads")

# In refit-map/ (and refit-scene/): the network on the route-flow prior
# trained again on its validation maps for the epochs chosen on them; its
# gain is over the class prior fitted on the training maps alone, as in
# every other row (refit-map-val0/ has the baselines on all 12 maps).
REFIT = ("semapp2-tiny-poisson-ll-refit",
         "the same network trained again with its validation maps, for the epochs they chose (`@refit`)")
ENS_REFIT = ("semapp2-tiny-poisson-ll-ens3-refit",
             "the same with 3 seeds, their distributions averaged (`@ens3@refit`)")

# In cnn-recal-map/ (and cnn-recal-scene/ where it ran): CNN-31 with the new
# recipe on the route-flow prior, its batch norms recalibrated every epoch.
CNN = ("semapp-cnn31-poisson-ll",
       "CNN-31, Poisson loss, correcting the route-flow log-linear model, 3 epochs, batch norms recalibrated")

# The same labels in routes-map/ and routes-scene/, where the log-linear
# model (and so the network's prior) also has the route-flow feature.
ROUTES = {
    "log-linear": "log-linear model with route flow (`--loglinear-routes`)",
    "semapp2-tiny-poisson-ll": "semapp2 tiny, Poisson loss, correcting the route-flow log-linear model",
}

# In shrink-map/ and shrink-scene/: the network on the route-flow prior with
# its correction weight chosen on the validation maps (`@shrink`).
SHRINK = {
    "semapp2-tiny-poisson-ll-shrink":
        "the same, its correction weight chosen on the validation maps (`@shrink`)",
    "semapp2-tiny-poisson-ll-ens3": "the same network (no weight), 3 seeds averaged",
}


def load(path):
    return json.loads(path.read_text()) if path.is_file() else None


def kl_by_map(report, method):
    return {
        r["test"]: r["metrics"]["kl"] for r in report["per_map"] if r["method"] == method
    }


def methods(report):
    return [s["method"] for s in report["summary"]]


def wilcoxon(report, a, b):
    for row in report["pairwise"]:
        if {row["a"], row["b"]} == {a, b}:
            return row.get("wilcoxon_p")
    return None


def stats(report, method):
    """(mean KL, mean information gain, wins over the class prior, maps, p)."""
    kl = kl_by_map(report, method)
    prior = kl_by_map(report, "class-prior")
    maps = sorted(set(kl) & set(prior))
    gains = [prior[m] - kl[m] for m in maps]
    # Equal to the rounding of f32 predictions is a tie (as in the reports).
    wins = sum(g > 1e-6 * max(prior[m], kl[m]) for g, m in zip(gains, maps))
    mean = lambda xs: sum(xs) / len(xs)
    p = None if method == "class-prior" else wilcoxon(report, method, "class-prior")
    return mean([kl[m] for m in maps]), mean(gains), wins, len(maps), p


def cell(report, method):
    if report is None or method not in methods(report):
        return ["not run"] * 3
    kl, gain, wins, n, p = stats(report, method)
    won = "-" if method == "class-prior" else f"{wins}/{n}" + ("" if p is None else f" (p {p:.2g})")
    return [f"{kl:.3f}", f"{gain:+.3f}", won]


def both_protocols_row(rows, prefix, method):
    """The row of `method` (label, name) from CONTEXT's `prefix`-map/ and
    `prefix`-scene/ reports, the scene column only once that run has every
    map the other has (a run still under way is not a row)."""
    label, name = method
    lomo, loso = (load(CONTEXT / f"{prefix}-map/report.json"),
                  load(CONTEXT / f"{prefix}-scene/report.json"))
    if lomo is not None and loso is not None and (
            set(kl_by_map(loso, label)) != set(kl_by_map(lomo, label))):
        loso = None
    if lomo is not None:
        rows.append("| " + " | ".join([name] + cell(lomo, label) + cell(loso, label)) + " |")


def results_table():
    lomo, loso, paper = (load(CONTEXT / "map/report.json"), load(CONTEXT / "scene/report.json"),
                         load(PAPER / "report.json"))
    if lomo is None:
        return "(no results yet: see docs/results/sdd13-context/README.md)"
    rows = [
        "| method | KL, map out | gain | beats class prior | KL, scene out | gain | beats class prior |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    # The baselines first, then the networks the README names (the seed
    # and stitching variants are in the experiment's own README).
    order = [m for m in NAMES if m in methods(lomo)]
    routes, routes_scene = (load(CONTEXT / "routes-map/report.json"),
                            load(CONTEXT / "routes-scene/report.json"))

    def routes_row(m):
        if any(r is not None and m in methods(r) for r in (routes, routes_scene)):
            rows.append("| " + " | ".join([ROUTES[m]] + cell(routes, m) + cell(routes_scene, m)) + " |")

    for m in order:
        rows.append("| " + " | ".join([NAMES.get(m, m)] + cell(lomo, m) + cell(loso, m)) + " |")
        if m == "log-linear":
            routes_row(m)  # the baselines stay together
    for m in ROUTES:
        if m != "log-linear":
            routes_row(m)
    shrink, shrink_scene, ens_scene = (load(CONTEXT / "shrink-map/report.json"),
                                       load(CONTEXT / "shrink-scene/report.json"),
                                       load(CONTEXT / "ens-scene/report.json"))
    for m in SHRINK:
        # Leave-one-scene-out, the ensemble ran in its own folder.
        scene = next((r for r in (shrink_scene, ens_scene) if r is not None and m in methods(r)), None)
        if any(r is not None and m in methods(r) for r in (shrink, scene)):
            rows.append("| " + " | ".join([SHRINK[m]] + cell(shrink, m) + cell(scene, m)) + " |")
    both_protocols_row(rows, "refit", REFIT)
    both_protocols_row(rows, "refit", ENS_REFIT)
    both_protocols_row(rows, "joint", JOINT)
    # Other networks with the new recipe, run leave-one-map-out on their own.
    mae, mae_scene = load(CONTEXT / "mae-map/report.json"), load(CONTEXT / "mae-scene/report.json")
    for m in methods(mae) if mae is not None else []:
        if m in NAMES and m not in order:
            rows.append("| " + " | ".join([NAMES[m]] + cell(mae, m) + cell(mae_scene, m)) + " |")
    both_protocols_row(rows, "cnn-recal", CNN)
    # The paper's recipes leave-one-scene-out ran in their own folder; a
    # run still under way is not a row.
    paper_scene = load(PAPER / "scene/report.json")
    if paper is not None:
        for m in methods(paper):
            if m in ("uniform", "class-prior", "log-linear"):
                continue
            scene = paper_scene
            if scene is not None and set(kl_by_map(scene, m)) != set(kl_by_map(paper, m)):
                scene = None
            rows.append("| " + " | ".join([NAMES.get(m, m)] + cell(paper, m) + cell(scene, m)) + " |")
    return "\n".join(rows)


def bench_table():
    b = load(BENCH)
    if b is None:
        return "(no benchmark yet: run bench/run.sh)"
    m = b["meta"]
    rows = [
        f"{m['date']}, {m['cpu']}, {m['cores']} cores ({m['flags']}), {m['rounds']} round(s); "
        "semapp's time over PyTorch's (< 1: semapp is faster):",
        "",
        "| row | PyTorch | semapp | semapp / PyTorch |",
        "| --- | ---: | ---: | ---: |",
    ]

    def t(x):
        return f"{x * 1000:.0f} ms" if x < 1 else f"{x:.2f} s"

    for r in b["rows"]:
        if "pytorch" not in r or "semapp" not in r:
            continue
        ratio = f"{r['ratio']:.2f}" if r["ratio"] >= 0.1 else f"{r['ratio']:.2g}"
        rows.append(f"| {r['label']} | {t(r['pytorch']['median'])} | {t(r['semapp']['median'])} | "
                    f"{ratio} |")
    return "\n".join(rows)


def fill(text, name, body):
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        sys.exit(f"README.md: markers {begin} ... {end} not found")
    return text[: i + len(begin)] + "\n" + body + "\n" + text[j:]


def main():
    readme = ROOT / "README.md"
    old = readme.read_text()
    new = fill(fill(old, "results", results_table()), "bench", bench_table())
    if "--check" in sys.argv[1:]:
        if new != old:
            sys.exit("README.md's tables differ from the results: run python3 docs/tables.py")
        return
    readme.write_text(new)


if __name__ == "__main__":
    main()
