#!/usr/bin/env python3
"""The coefficients of the forward GELU's erf (crates/semapp-core/src/kernels/gelu.rs).

Run (from the repository root, with any Python 3 that has numpy, such as
the bench/.venv that bench/run.sh creates):

    bench/.venv/bin/python bench/reference/erf_fit.py

erf(a) on [0, 3.92] as a * P(a^2) / Q(a^2), P of degree 6 and Q of degree 4
with Q(0) = 1. Beyond 3.92, erf(a) is 1 in f32 (erfc(3.92) = 1.3e-8, under
half an ulp of 1), so the kernel returns exactly +-1 there. The fit is a
linearised least-squares rational fit (Sanathanan-Koerner iteration: each
step divides the residual by the previous denominator) with Lawson-style
weights that push it towards the minimax solution; the best iterate's
coefficients are rounded to f32 and printed. The script then evaluates the
f32 coefficients in f32 arithmetic (Horner, unfused, as the kernels without
FMA do) on 1,000,001 points of [0, 4.5] and prints the largest absolute
error against math.erf, and the same for the Abramowitz-Stegun 7.1.26
formula that the kernels used before (and still use in the backward, with an
exact exp here to isolate the formula).

Deterministic: no random numbers; same output on every run of the same numpy.
"""

import math

import numpy as np

A = 3.92
DEG_P, DEG_Q = 6, 4

erf = np.vectorize(math.erf)


def fit(iterations=120):
    k = np.arange(4000)
    nodes = np.concatenate([(A / 2) * (1 - np.cos(np.pi * (k + 0.5) / 4000)), np.linspace(0, A, 4000)])
    a = np.sort(nodes)
    s = a * a
    f = erf(a)
    weights = np.ones_like(a)
    q_prev = np.ones_like(a)
    best = None
    for it in range(iterations):
        cols = [a * s**i for i in range(DEG_P + 1)] + [-f * s**j for j in range(1, DEG_Q + 1)]
        scale = np.sqrt(weights) / q_prev
        sol, *_ = np.linalg.lstsq(np.stack(cols, 1) * scale[:, None], f * scale, rcond=None)
        p = sol[: DEG_P + 1]
        q = np.concatenate([[1.0], sol[DEG_P + 1 :]])
        q_val = np.polyval(q[::-1], s)
        err = a * np.polyval(p[::-1], s) / q_val - f
        worst = np.abs(err).max()
        if best is None or worst < best[0]:
            best = (worst, p.copy(), q.copy())
        q_prev = q_val
        if it > 10:
            weights = weights * np.sqrt(np.abs(err) + 1e-30)
            weights /= weights.mean()
    return best


def horner32(coefs, x):
    acc = np.full_like(x, np.float32(coefs[-1]))
    for c in coefs[-2::-1]:
        acc = (acc * x + np.float32(c)).astype(np.float32)
    return acc


def rational32(p, q, a):
    a = np.minimum(a, np.float32(A))
    s = (a * a).astype(np.float32)
    e = (a * horner32(p, s) / horner32(q, s)).astype(np.float32)
    return np.where(a >= np.float32(A), np.float32(1), e)


def abramowitz_stegun32(a):
    f = np.float32
    t = (f(1) / (f(0.3275911) * a + f(1))).astype(f)
    poly = horner32([-0.28449674, 1.4214138, -1.453152, 1.0614054], t)
    poly = (t * (poly * t + f(0.2548296))).astype(f)
    gauss = np.exp(-(a.astype(np.float64) ** 2)).astype(f)
    return (f(1) - poly * gauss).astype(f)


def main():
    worst64, p, q = fit()
    p32, q32 = p.astype(np.float32), q.astype(np.float32)
    print(f"fit in f64: max |error| {worst64:.3g} on [0, {A}]")
    print("P (a^0 .. a^12, even powers of a, times a):", ", ".join(f"{float(c):.9e}" for c in p32))
    print("Q (a^0 .. a^8):", ", ".join(f"{float(c):.9e}" for c in q32))
    a = np.linspace(0, 4.5, 1_000_001).astype(np.float32)
    exact = erf(a.astype(np.float64))
    for name, approx in [("rational", rational32(p32, q32, a)), ("Abramowitz-Stegun 7.1.26", abramowitz_stegun32(a))]:
        d = np.abs(approx.astype(np.float64) - exact)
        print(f"{name} in f32: max |error| {d.max():.3g} at a = {a[d.argmax()]:.4f}")


if __name__ == "__main__":
    main()
