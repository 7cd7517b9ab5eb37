#!/usr/bin/env python3
"""Reference values for the semapp `metrics` module (KL, paper EMD, spatial EMD).

Run (from the repository root, in a venv with numpy, scipy and POT):

    python3 bench/reference/metrics_reference.py

Everything is deterministic: the inputs come from a fixed numpy seed, are
rounded to 3 decimals (so their decimal text is exact in both Python and Rust)
and are printed as Rust array literals next to the reference numbers, so the
Rust tests can be checked against this output line by line.

Conventions reproduced here (and in Rust):
  * P (ground truth) and Q (prediction) are normalised to sum 1 first.
  * KL: zeros replaced by eps = 1e-12 *without* renormalising (as the paper did).
  * paper EMD: each map quantised to uint8 by its own maximum,
    v = (x / max * 255).astype(np.uint8) (truncation), then the two 256-bin
    histograms of pixel counts are fed to scipy.stats.wasserstein_distance as
    *sample values*.
  * spatial EMD: POT ot.emd2 between the normalised maps, ground distance
    between cell centres (col * cell_m, row * cell_m) in metres, 'cityblock'
    and 'euclidean'.
"""

import numpy as np
import ot
import scipy
import scipy.stats

EPS = 1e-12


def normalise(x):
    x = np.asarray(x, dtype=np.float64)
    return x / x.sum()


def kl(p, q, eps=EPS):
    p = normalise(p).copy()
    q = normalise(q).copy()
    p[p == 0] = eps
    q[q == 0] = eps
    return float(np.sum(p * np.log(p / q)))


def quantise_u8(x):
    x = np.asarray(x, dtype=np.float64)
    return (x / x.max() * 255).astype(np.uint8)


def count_hist(v):
    return np.bincount(v.ravel(), minlength=256)


def paper_emd(p, q):
    hp = count_hist(quantise_u8(p))
    hq = count_hist(quantise_u8(q))
    w = float(scipy.stats.wasserstein_distance(hp, hq))
    # Equal sample counts (256 each): W1 = mean |sorted(hp) - sorted(hq)|.
    alt = float(np.mean(np.abs(np.sort(hp) - np.sort(hq))))
    assert abs(w - alt) < 1e-12, (w, alt)
    return w


def spatial_emd(p, q, cell_m, metric):
    h, w = p.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xy = np.stack([cols.ravel() * cell_m, rows.ravel() * cell_m], axis=1).astype(np.float64)
    m = ot.dist(xy, xy, metric=metric)
    return float(ot.emd2(normalise(p).ravel(), normalise(q).ravel(), m, numItermax=10_000_000))


def rust_array(name, x):
    vals = ", ".join(repr(float(v)) for v in np.asarray(x).ravel())
    return f"const {name}: [f64; {x.size}] = [{vals}];"


def random_grid(rng, h, w, zero_frac):
    x = np.round(rng.random((h, w)), 3)
    x[rng.random((h, w)) < zero_frac] = 0.0
    if x.sum() == 0:
        x[0, 0] = 1.0
    return x


def blob_grid(rng, h, w, n_blobs):
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    x = np.zeros((h, w))
    for _ in range(n_blobs):
        r0, c0 = rng.uniform(0, h), rng.uniform(0, w)
        s = rng.uniform(0.8, 2.5)
        x += np.exp(-((rows - r0) ** 2 + (cols - c0) ** 2) / (2 * s * s))
    x = np.round(x / x.max(), 3)  # small values round to exact zeros
    return x


def main():
    print(f"# numpy {np.__version__}, scipy {scipy.__version__}, POT {ot.__version__}")
    # numpy float -> uint8 conversion truncates towards zero (floor for x >= 0):
    print("# astype(np.uint8) of [254.9999, 127.5, 0.999, 1.0, 255.0] ->",
          np.array([254.9999, 127.5, 0.999, 1.0, 255.0]).astype(np.uint8).tolist())
    k = np.arange(256) / 255.0
    print("# cells with floor(k/255*255) != k for k in 0..=255:",
          int(np.sum((k / k.max() * 255).astype(np.uint8) != np.arange(256))))

    rng = np.random.default_rng(20240612)
    cases = []
    cases.append(("A", 4, 3, 0.5, random_grid(rng, 3, 4, 0.3), random_grid(rng, 3, 4, 0.3)))
    cases.append(("B", 6, 5, 0.1, random_grid(rng, 5, 6, 0.2), random_grid(rng, 5, 6, 0.4)))
    cases.append(("C", 7, 7, 0.25, random_grid(rng, 7, 7, 0.7), random_grid(rng, 7, 7, 0.7)))
    cases.append(("D", 12, 10, 0.2, blob_grid(rng, 10, 12, 3), blob_grid(rng, 10, 12, 4)))
    ramp = (np.arange(256) / 255.0).reshape(16, 16)
    cases.append(("E", 16, 16, 1.0, ramp, np.round(ramp ** 2, 3)))

    for name, w, h, cell_m, p, q in cases:
        assert p.shape == (h, w) and q.shape == (h, w)
        print(f"\n// ---- case {name}: width {w}, height {h}, cell_m {cell_m}")
        print(rust_array(f"{name}_P", p))
        print(rust_array(f"{name}_Q", q))
        print(f"// kl(P||Q, 1e-12)      = {kl(p, q)!r}")
        print(f"// kl(Q||P, 1e-12)      = {kl(q, p)!r}")
        print(f"// paper_emd(P, Q)      = {paper_emd(p, q)!r}")
        if h * w <= 200:
            print(f"// ot.emd2 cityblock m  = {spatial_emd(p, q, cell_m, 'cityblock')!r}")
            print(f"// ot.emd2 euclidean m  = {spatial_emd(p, q, cell_m, 'euclidean')!r}")


if __name__ == "__main__":
    main()
