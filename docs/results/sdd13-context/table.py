#!/usr/bin/env python3
"""The headline table of this experiment from its two report.json files.

    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --seeds [map|scene]
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --versus mae-map METHOD
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --alone stops-map METHOD [OTHER_FOLDER OTHER_METHOD]
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --routes map|scene
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --shrink map|scene
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --variants FOLDER [VARIANT ...]
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --against FOLDER OTHER [VARIANT ...]
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --blend FOLDER
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --joint FOLDER [OTHER ...]
    python3 docs/results/sdd13-context/table.py docs/results/sdd13-context --refit FOLDER VAL0_FOLDER [METHOD ...]

For each method: mean KL(P||Q) and information gain over the class prior
(KL(class prior) - KL(method), nats) under leave-one-map-out and
leave-one-scene-out, and the maps it wins against the class prior and the
log-linear model, with the two-sided Wilcoxon signed-rank p-value.
With --seeds: per map (leave-one-map-out, or leave-one-scene-out with
--seeds scene), KL of the network trained from
seeds 0, 1 and 2, their spread, the 3-seed ensemble with and without
test-time symmetries and tapered stitching, and the class prior.
With --versus FOLDER METHOD: per map (leave-one-scene-out for a FOLDER
ending in "scene", else leave-one-map-out), METHOD of that
folder's report beside semapp2 and the baselines, with exact Wilcoxon p.
With --alone FOLDER METHOD: the same against that folder's baselines only
(e.g. the network on stops; on speed, its MAE in m/s). Either with
OTHER_FOLDER OTHER_METHOD after METHOD: that run's method beside them too,
on the test maps FOLDER has, refused unless its folds are the same (e.g.
CNN-31 beside semapp2).
With --routes map|scene: per map, routes-map/ (or routes-scene/), where
the log-linear model has the route-flow feature: its network and its
log-linear model beside the class prior and, from map/ (scene/), the
log-linear model without routes and semapp2 on it (seed 0, 3 seeds).
With --shrink map|scene: per map, shrink-map/ (or shrink-scene/): the
network on the route-flow prior as trained and with its correction
weight chosen on the validation maps (@shrink, the weights chosen), the
same trained against cross-fitted priors (@xfit) and for the 3-seed
ensemble where they ran, and the baselines, with exact Wilcoxon p of each
network against each baseline and against the network it varies.
With --variants FOLDER [VARIANT ...]: per map, every variant of the
network on the route-flow prior in FOLDER's report (seeds, ensembles,
@shrink, @mix; or only the VARIANTs named, e.g. `network mix ens3`),
the correction weights and prior shares chosen, and the baselines, with
exact Wilcoxon p of each against the baselines and against the variant
it adds @shrink or @mix to.
With --against FOLDER OTHER [VARIANT ...]: per map, each variant and
baseline of FOLDER beside the same method in OTHER (the same folds run
another way, e.g. validated by place), with exact Wilcoxon p of FOLDER's
against OTHER's.
With --blend FOLDER: per map, every method of FOLDER but uniform (the
networks, their blends, the baselines), and the maps each network or
blend wins against the baselines and each blend against each of the
others, with exact Wilcoxon p.
With --joint FOLDER [OTHER ...]: per map, the networks of FOLDER and of
each OTHER folder (the same folds run with other flags, e.g. another
--select-by; refused unless their class priors agree on every map) beside
FOLDER's baselines, and the maps each network wins against the baselines
and against FOLDER's first network, with exact Wilcoxon p.
With --refit FOLDER VAL0_FOLDER: per map, the networks of FOLDER (as
trained, and @refit on the validation maps too) beside its baselines
(fitted on the training maps) and VAL0_FOLDER's (a --val 0 run of the
same folds: fitted on the training and validation maps, as the refit
network is), the maps each network wins against each baseline, each
refit against the network it retrains and other refits (seeds,
ensembles) against seed 0's, with exact Wilcoxon p, and the mean without
gates0 (never a test map in the paper); METHODs, if given, are the
networks shown.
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


NET = "semapp2-tiny-poisson-ll"
SEED_COLUMNS = [
    (NET, "seed 0"),
    (NET + "-seed1", "seed 1"),
    (NET + "-seed2", "seed 2"),
    (NET + "-tta-taper", "seed 0, TTA + taper"),
    (NET + "-ens3", "3 seeds"),
    (NET + "-tta-taper-ens3", "3 seeds, TTA + taper"),
    ("class-prior", "class prior"),
    ("log-linear", "log-linear"),
]


def kl_by_test(report):
    """test map -> method -> KL(P||Q) of a report's per-map results."""
    kl = {}
    for r in report["per_map"]:
        kl.setdefault(r["test"], {})[r["method"]] = r["metrics"]["kl"]
    return kl


def seeds(report):
    kl = kl_by_test(report)
    cols = [(m, name) for m, name in SEED_COLUMNS if any(m in v for v in kl.values())]
    print("| map | " + " | ".join(name for _, name in cols) + " | seed spread (std) |")
    print("| --- |" + " --- |" * (len(cols) + 1))
    mean = lambda xs: sum(xs) / len(xs)
    for test in sorted(kl):
        row = kl[test]
        single = [row[m] for m, _ in SEED_COLUMNS[:3] if m in row]
        spread = (mean([(x - mean(single)) ** 2 for x in single]) ** 0.5) if single else float("nan")
        cells = ["%.3f" % row[m] if m in row else "-" for m, _ in cols]
        print("| %s | %s | %.3f |" % (test.replace("stanford_", ""), " | ".join(cells), spread))
    means = []
    for m, _ in cols:
        xs = [v[m] for v in kl.values() if m in v]
        means.append("%.3f" % mean(xs) if xs else "-")
    print("| mean | %s | |" % " | ".join(means))


def diff(a, b):
    """a - b, or 0 where the two agree to the rounding of the f32
    predictions they come from (relative 1e-6; the report's ties)."""
    return 0.0 if abs(a - b) <= 1e-6 * max(abs(a), abs(b)) else a - b


def signed_rank_p(diffs):
    """Two-sided exact Wilcoxon signed-rank p-value (zeros dropped, ties
    given mean ranks), by enumerating every sign pattern."""
    d = [x for x in diffs if x != 0]
    n = len(d)
    if n == 0:
        return 1.0
    order = sorted(range(n), key=lambda i: abs(d[i]))
    ranks = [0.0] * n
    i = 0
    while i < n:
        j = i
        while j + 1 < n and abs(d[order[j + 1]]) == abs(d[order[i]]):
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    w = sum(r for r, x in zip(ranks, d) if x > 0)
    mid = sum(ranks) / 2
    extreme = 0
    for mask in range(1 << n):
        s = sum(ranks[k] for k in range(n) if mask >> k & 1)
        if abs(s - mid) >= abs(w - mid) - 1e-9:
            extreme += 1
    return extreme / (1 << n)


def other_network(root, folder, method, alone=False, beside=None):
    """Per map: `method` of `folder` against semapp2 (seed 0, the 3-seed
    ensemble) and the baselines of the same folds, with exact Wilcoxon p;
    `alone`: against the baselines of `folder` only (another target; for
    speed the metric is the MAE in m/s, and the median speed is a
    baseline too)."""
    reports = [load(root / folder)]
    speed = reports[0]["config"]["target"] == "speed"
    metric = "speed_mae_mps" if speed else "kl"
    others = [("class-prior", "class prior"), ("log-linear", "log-linear")]
    if speed:
        others = [("uniform", "median speed")] + others
    if not alone:
        reports.append(load(root / ("scene" if folder.endswith("scene") else "map")))
        others = [(NET, "semapp2 seed 0"), (NET + "-ens3", "semapp2, 3 seeds")] + others
    kl = {}
    for rep in reports:
        for r in rep["per_map"]:
            kl.setdefault(r["test"], {})[r["method"]] = r["metrics"][metric]
    if beside:
        # Another run's method on the same test maps, refused unless its
        # folds are these (the same training and validation maps).
        other_folder, other_method = beside
        label = "%s (%s)" % (other_method, other_folder)
        split = {r["test"]: (r["train"], sorted(r["val"])) for r in reports[0]["per_map"]}
        for r in load(root / other_folder)["per_map"]:
            if r["method"] == other_method and r["test"] in kl:
                if (r["train"], sorted(r["val"])) != split[r["test"]]:
                    sys.exit("%s: %s's fold differs from %s's" % (r["test"], other_folder, folder))
                kl[r["test"]][label] = r["metrics"][metric]
        others = [(label, label)] + others
    print("| map | %s | %s |" % (method, " | ".join(n for _, n in others)))
    print("| --- |" + " --- |" * (len(others) + 1))
    for test in sorted(kl):
        row = kl[test]
        print("| %s | %.3f | %s |" % (test.replace("stanford_", ""), row[method],
                                      " | ".join("%.3f" % row[m] for m, _ in others)))
    mean = lambda xs: sum(xs) / len(xs)
    print("| mean | %.3f | %s |" % (mean([v[method] for v in kl.values()]),
                                    " | ".join("%.3f" % mean([v[m] for v in kl.values()]) for m, _ in others)))
    wins = []
    for m, name in others:
        d = [diff(v[m], v[method]) for v in kl.values()]
        wins.append("%d/%d (p %.3g)" % (sum(x > 0 for x in d), len(d), signed_rank_p(d)))
    print("| %s better on | | %s |" % (method, " | ".join(wins)))


def routes(root, proto):
    """Per map: the routes folder's network and log-linear model against
    the class prior and the same protocol's results without routes."""
    new, old = load(root / ("routes-" + proto)), load(root / proto)
    cols = [
        (new, NET, "network, routes"),
        (new, "log-linear", "log-linear, routes"),
        (new, "class-prior", "class prior"),
        (old, "log-linear", "log-linear"),
        (old, NET, "network seed 0"),
        (old, NET + "-ens3", "network, 3 seeds"),
    ]
    kl = {}
    for i, (rep, m, _) in enumerate(cols):
        for r in rep["per_map"]:
            if r["method"] == m:
                kl.setdefault(r["test"], {})[i] = r["metrics"]["kl"]
    maps = sorted(t for t in kl if len(kl[t]) == len(cols))
    print("| map | %s |" % " | ".join(n for _, _, n in cols))
    print("| --- |" + " --- |" * len(cols))
    for t in maps:
        print("| %s | %s |" % (t.replace("stanford_", ""),
                               " | ".join("%.3f" % kl[t][i] for i in range(len(cols)))))
    mean = lambda xs: sum(xs) / len(xs)
    print("| mean | %s |" % " | ".join("%.3f" % mean([kl[t][i] for t in maps])
                                       for i in range(len(cols))))
    for a in (0, 1):
        row = []
        for i in range(len(cols)):
            if i <= a:
                row.append("")
                continue
            d = [diff(kl[t][i], kl[t][a]) for t in maps]
            row.append("%d/%d (p %.3g)" % (sum(x > 0 for x in d), len(d), signed_rank_p(d)))
        print("| %s better on | %s |" % (cols[a][2], " | ".join(row)))


def shrink(root, proto):
    """Per map: the networks of shrink-<proto>/ with and without @shrink
    beside the baselines of the same folds."""
    rep = load(root / ("shrink-" + proto))
    cols = [
        (NET, "network"),
        (NET + "-shrink", "network, @shrink"),
        (NET + "-xfit", "cross-fitted prior"),
        (NET + "-xfit-shrink", "cross-fitted, @shrink"),
        (NET + "-ens3", "3 seeds"),
        (NET + "-ens3-shrink", "3 seeds, @shrink"),
        ("log-linear", "log-linear, routes"),
        ("class-prior", "class prior"),
    ]
    kl, weights = {}, {}
    for r in rep["per_map"]:
        kl.setdefault(r["test"], {})[r["method"]] = r["metrics"]["kl"]
        if r.get("correction_weights"):
            weights.setdefault(r["test"], {})[r["method"]] = r["correction_weights"]
    maps = sorted(kl)
    cols = [(m, n) for m, n in cols if all(m in kl[t] for t in maps)]
    fmt_w = lambda ws: "/".join("%g" % w for w in ws)
    print("| map | %s | weights chosen |" % " | ".join(n for _, n in cols))
    print("| --- |" + " --- |" * (len(cols) + 1))
    for t in maps:
        ws = [fmt_w(weights.get(t, {}).get(m, [])) for m, _ in cols if m.endswith("-shrink")]
        print("| %s | %s | %s |" % (t.replace("stanford_", ""),
                                    " | ".join("%.3f" % kl[t][m] for m, _ in cols), " ; ".join(ws)))
    mean = lambda xs: sum(xs) / len(xs)
    print("| mean | %s | |" % " | ".join("%.3f" % mean([kl[t][m] for t in maps]) for m, _ in cols))
    for a, name in cols:
        if not a.startswith(NET):
            continue
        # Against the baselines, and against the network it varies: without
        # @shrink, or without the cross-fitted prior.
        base = {a[: -len("-shrink")], a.replace("-xfit", "")} - {a}
        row = []
        for b, _ in cols:
            if b.startswith(NET) and b not in base:
                row.append("")
                continue
            d = [diff(kl[t][b], kl[t][a]) for t in maps]
            row.append("%d/%d (p %.3g)" % (sum(x > 0 for x in d), len(d), signed_rank_p(d)))
        print("| %s better on | %s | |" % (name, " | ".join(row)))


def variants(root, folder, only=()):
    """Per map: the network variants of FOLDER's report (all, or those
    named in `only`) beside its baselines, with what @shrink and @mix chose."""
    rep = load(root / folder)
    nets = [s["method"] for s in rep["summary"] if s["method"].startswith(NET)]
    if only:
        nets = [m for m in nets if (m[len(NET):].lstrip("-") or "network") in only]
    cols = nets + ["log-linear", "class-prior"]
    kl, chosen = {}, {}
    for r in rep["per_map"]:
        kl.setdefault(r["test"], {})[r["method"]] = r["metrics"]["kl"]
        for key, tag in (("correction_weights", "w"), ("prior_mixes", "a")):
            if r.get(key) and r["method"] in nets:
                chosen.setdefault(r["test"], []).append(
                    "%s %s %s" % (r["method"][len(NET):].lstrip("-"), tag,
                                  "/".join("%g" % v for v in r[key])))
    maps = sorted(kl)
    cols = [m for m in cols if all(m in kl[t] for t in maps)]
    name = lambda m: m[len(NET):].lstrip("-") or "network" if m.startswith(NET) else m
    print("| map | %s | chosen (w: correction weight, a: prior share) |" % " | ".join(name(m) for m in cols))
    print("| --- |" + " --- |" * (len(cols) + 1))
    for t in maps:
        print("| %s | %s | %s |" % (t.replace("stanford_", ""),
                                    " | ".join("%.3f" % kl[t][m] for m in cols),
                                    "; ".join(chosen.get(t, []))))
    mean = lambda xs: sum(xs) / len(xs)
    print("| mean | %s | |" % " | ".join("%.3f" % mean([kl[t][m] for t in maps]) for m in cols))
    for a in nets:
        if a not in cols:
            continue
        # Against the baselines, and against the variant without its last
        # @shrink / @mix.
        base = a
        for suffix in ("-mix", "-shrink"):
            if base.endswith(suffix):
                base = base[: -len(suffix)]
                break
        row = []
        for b in cols:
            if b.startswith(NET) and (b == a or b != base):
                row.append("")
                continue
            d = [diff(kl[t][b], kl[t][a]) for t in maps]
            row.append("%d/%d (p %.3g)" % (sum(x > 0 for x in d), len(d), signed_rank_p(d)))
        print("| %s better on | %s | |" % (name(a), " | ".join(row)))


def against(root, folder, other, only=()):
    """Per map: each network variant (all, or those in `only`) and baseline
    of FOLDER beside the same method of OTHER, and FOLDER's wins over
    OTHER's with exact Wilcoxon p."""
    reps = [load(root / folder), load(root / other)]
    kl = [kl_by_test(rep) for rep in reps]
    name = lambda m: m[len(NET):].lstrip("-") or "network" if m.startswith(NET) else m
    methods = [s["method"] for s in reps[0]["summary"]]
    methods = [m for m in methods if not m.startswith(NET) or not only or name(m) in only]
    maps = sorted(kl[0])
    methods = [m for m in methods if all(m in kl[s].get(t, {}) for s in (0, 1) for t in maps)]
    print("| map | %s |" % " | ".join("%s, %s | %s, %s" % (name(m), folder, name(m), other)
                                      for m in methods))
    print("| --- |" + " --- |" * (2 * len(methods)))
    for t in maps:
        print("| %s | %s |" % (t.replace("stanford_", ""),
                               " | ".join("%.3f | %.3f" % (kl[0][t][m], kl[1][t][m]) for m in methods)))
    mean = lambda xs: sum(xs) / len(xs)
    print("| mean | %s |" % " | ".join("%.3f | %.3f" % (mean([kl[0][t][m] for t in maps]),
                                                         mean([kl[1][t][m] for t in maps]))
                                       for m in methods))
    row = []
    for m in methods:
        d = [diff(kl[1][t][m], kl[0][t][m]) for t in maps]
        row.append("%d/%d (p %.3g) | " % (sum(x > 0 for x in d), len(d), signed_rank_p(d)))
    print("| %s better on | %s" % (folder, " | ".join(row)))


def blends(root, folder):
    """Per map: the networks and blends of FOLDER beside its baselines;
    each network's and blend's wins over the baselines, and each blend's
    over every other method."""
    rep = load(root / folder)
    kl = kl_by_test(rep)
    maps = sorted(kl)
    cols = [s["method"] for s in rep["summary"] if s["method"] != "uniform"]
    cols = [m for m in cols if all(m in kl[t] for t in maps)]
    baselines = ("class-prior", "log-linear")
    kl_and_wins(kl, [(m, m) for m in cols], baselines,
                lambda a, b: a.startswith("blend-") or b in baselines)


def kl_and_wins(kl, cols, baselines, compared, paper_mean=False):
    """Per map the KL of every column (key, name) of `kl` (test -> key ->
    KL) and their mean, then for each column but the baselines the maps it
    wins against each column b with `compared(a, b)`, with exact Wilcoxon p.
    With `paper_mean`, also the mean without gates0, which the paper
    never tested on."""
    maps = sorted(kl)
    print("| map | %s |" % " | ".join(name for _, name in cols))
    print("| --- |" + " --- |" * len(cols))
    for t in maps:
        print("| %s | %s |" % (t.replace("stanford_", ""),
                               " | ".join("%.3f" % kl[t][m] for m, _ in cols)))
    mean = lambda xs: sum(xs) / len(xs)
    print("| mean | %s |" % " | ".join("%.3f" % mean([kl[t][m] for t in maps]) for m, _ in cols))
    paper = [t for t in maps if t != "stanford_gates0"]
    if paper_mean and len(paper) < len(maps):
        print("| mean without gates0 (never a test map in the paper) | %s |"
              % " | ".join("%.3f" % mean([kl[t][m] for t in paper]) for m, _ in cols))
    for a, name in cols:
        if a in baselines:
            continue
        row = []
        for b, _ in cols:
            if b == a or not compared(a, b):
                row.append("")
                continue
            d = [diff(kl[t][b], kl[t][a]) for t in maps]
            row.append("%d/%d (p %.3g)" % (sum(x > 0 for x in d), len(d), signed_rank_p(d)))
        print("| %s better on | %s |" % (name, " | ".join(row)))


def joint(root, folder, others):
    """Per map: the networks of FOLDER and of each OTHER folder beside
    FOLDER's baselines; each network's wins over the baselines and over
    FOLDER's first network."""
    baselines = ("class-prior", "log-linear")
    kl, cols = {}, []
    for i, f in enumerate([folder] + others):
        rep = load(root / f)
        here = kl_by_test(rep)
        if i == 0:
            kl = here
            nets = [s["method"] for s in rep["summary"]
                    if s["method"] not in baselines + ("uniform",)]
            cols += [(m, m) for m in nets]
            continue
        if sorted(here) != sorted(kl) or any(
                abs(here[t]["class-prior"] - kl[t]["class-prior"]) > 1e-9 for t in kl):
            sys.exit(f"{f}: not the folds of {folder} (its class prior differs)")
        for s in rep["summary"]:
            m = s["method"]
            if m in baselines + ("uniform",):
                continue
            name = f"{m} ({f})"
            for t in kl:
                kl[t][name] = here[t][m]
            cols.append((name, name))
    cols += [(b, b) for b in baselines]
    first = cols[0][0]
    kl_and_wins(kl, cols, baselines, lambda a, b: b in baselines or b == first)


def refit(root, folder, val0, only=()):
    """Per map: FOLDER's networks (those named in `only`, if any) and
    baselines beside VAL0_FOLDER's baselines (fitted on the maps the refit
    network trains on), on the maps where every one of them has a result."""
    rep = load(root / folder)
    kl = kl_by_test(rep)
    for r in load(root / val0)["per_map"]:
        if r["test"] in kl:
            kl[r["test"]][r["method"] + " (val 0)"] = r["metrics"]["kl"]
    baselines = ("class-prior", "log-linear", "class-prior (val 0)", "log-linear (val 0)")
    # In the order the cross-validation lists them (any network: semapp2,
    # MAE-semapp2, ...).
    nets = [s["method"] for s in rep["summary"] if s["method"] not in baselines + ("uniform",)
            and (not only or s["method"] in only)]
    cols = [(m, m) for m in nets] + [(b, b) for b in baselines]
    for t in sorted(kl):
        if any(m not in kl[t] for m, _ in cols):
            print(f"{t} left out: not every method has a result there", file=sys.stderr)
            del kl[t]
    # Seed 0's refit: the first network's name with "-refit".
    refit0 = (nets[0] if nets else NET) + "-refit"

    def compared(a, b):
        # A refit against the network it retrains, and any other refit
        # (another seed, an ensemble) against seed 0's.
        return (b in baselines or (a.endswith("-refit") and b == a[: -len("-refit")])
                or (a.endswith("-refit") and a != refit0 and b == refit0))

    kl_and_wins(kl, cols, baselines, compared, paper_mean=True)


def main():
    root = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    if "--refit" in sys.argv:
        rest = sys.argv[sys.argv.index("--refit") + 1:]
        refit(root, rest[0], rest[1], rest[2:])
        return
    if "--joint" in sys.argv:
        rest = sys.argv[sys.argv.index("--joint") + 1:]
        joint(root, rest[0], rest[1:])
        return
    if "--blend" in sys.argv:
        blends(root, sys.argv[sys.argv.index("--blend") + 1])
        return
    if "--against" in sys.argv:
        rest = sys.argv[sys.argv.index("--against") + 1:]
        against(root, rest[0], rest[1], rest[2:])
        return
    if "--variants" in sys.argv:
        rest = sys.argv[sys.argv.index("--variants") + 1:]
        variants(root, rest[0], rest[1:])
        return
    if "--shrink" in sys.argv:
        rest = sys.argv[sys.argv.index("--shrink") + 1:]
        shrink(root, rest[0] if rest and rest[0] in ("map", "scene") else "map")
        return
    if "--routes" in sys.argv:
        rest = sys.argv[sys.argv.index("--routes") + 1:]
        routes(root, rest[0] if rest and rest[0] in ("map", "scene") else "map")
        return
    for flag in ("--versus", "--alone"):
        if flag in sys.argv:
            rest = sys.argv[sys.argv.index(flag) + 1:]
            folder, method = rest[:2]
            beside = rest[2:4] if len(rest) >= 4 else None
            other_network(root, folder, method, alone=flag == "--alone", beside=beside)
            return
    if "--seeds" in sys.argv:
        rest = sys.argv[sys.argv.index("--seeds") + 1:]
        proto = rest[0] if rest and rest[0] in ("map", "scene") else "map"
        seeds(load(root / proto))
        return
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
