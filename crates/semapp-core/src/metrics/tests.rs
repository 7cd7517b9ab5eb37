//! Hand-worked values and invariants of the metrics.

use super::simplex::tests::{assert_certified_optimal, Rng};
use super::spatial::{
    bipartite_cells, grid16_cells, grid16_problem, manhattan_grid_cells, manhattan_grid_problem,
    net_supply, PairCost, MOVES_16,
};
use super::*;

const MANHATTAN: GroundDistance = GroundDistance::Manhattan;
const EUCLIDEAN: GroundDistance = GroundDistance::Euclidean;

fn emd(p: &[f64], q: &[f64], w: usize, h: usize, cell_m: f64, g: GroundDistance) -> f64 {
    spatial_emd(p, q, w, h, cell_m, g).unwrap().metres
}

fn assert_close(actual: f64, expected: f64, tol: f64, what: &str) {
    assert!(
        (actual - expected).abs() <= tol,
        "{what}: got {actual}, expected {expected} (tolerance {tol})"
    );
}

/// Random grid with roughly `zero_frac` exact zeros and at least one
/// positive cell.
fn random_grid(rng: &mut Rng, n: usize, zero_frac: f64) -> Vec<f64> {
    let mut g: Vec<f64> = (0..n)
        .map(|_| {
            if rng.unit() < zero_frac {
                0.0
            } else {
                rng.unit()
            }
        })
        .collect();
    if g.iter().all(|&x| x == 0.0) {
        g[rng.below(n as u64) as usize] = 1.0;
    }
    g
}

/// 1-D W1 between two histograms on unit-spaced points: sum |CDF_a - CDF_b|.
fn w1_1d(a: &[f64], b: &[f64]) -> f64 {
    let (sa, sb): (f64, f64) = (a.iter().sum(), b.iter().sum());
    let (mut ca, mut cb, mut total) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ca += x / sa;
        cb += y / sb;
        total += (ca - cb).abs();
    }
    total
}

fn marginals(g: &[f64], w: usize, h: usize) -> (Vec<f64>, Vec<f64>) {
    let mut cols = vec![0.0; w];
    let mut rows = vec![0.0; h];
    for r in 0..h {
        for c in 0..w {
            cols[c] += g[r * w + c];
            rows[r] += g[r * w + c];
        }
    }
    (cols, rows)
}

// ---------------------------------------------------------------- KL by hand

#[test]
fn kl_two_point_by_hand() {
    // P = [1, 3] -> [1/4, 3/4]; Q = [1, 1] -> [1/2, 1/2].
    let p = [1.0, 3.0];
    let q = [1.0, 1.0];
    let forward = 0.25 * (0.25f64 / 0.5).ln() + 0.75 * (0.75f64 / 0.5).ln();
    let reverse = 0.5 * (0.5f64 / 0.25).ln() + 0.5 * (0.5f64 / 0.75).ln();
    assert_close(
        kl_divergence(&p, &q, 2, 1, PAPER_EPS).unwrap(),
        forward,
        1e-15,
        "KL",
    );
    assert_close(
        reverse_kl(&p, &q, 2, 1, PAPER_EPS).unwrap(),
        reverse,
        1e-15,
        "reverse",
    );
    assert!((forward - 0.130_812_035_941_137_1).abs() < 1e-15);
    assert!((reverse - 0.143_841_036_225_890_4).abs() < 1e-15);
}

#[test]
fn kl_replaces_zeros_without_renormalising() {
    // P = [1, 0], Q = [0, 1]: with zeros -> eps and no renormalisation,
    // KL = 1 * ln(1 / eps) + eps * ln(eps / 1) = -(1 - eps) ln eps.
    let p = [1.0, 0.0];
    let q = [0.0f32, 1.0];
    for eps in [PAPER_EPS, 1e-3] {
        let expected = -(1.0 - eps) * eps.ln();
        let got = kl_divergence(&p, &q, 1, 2, eps).unwrap();
        assert_close(got, expected, 1e-14 * expected, "KL with zeros");
        assert_close(
            reverse_kl(&p, &q, 1, 2, eps).unwrap(),
            expected,
            1e-14 * expected,
            "rev",
        );
    }
    // Renormalising after the replacement would give ((1 - e) / (1 + e)) * -ln e:
    // visibly different for e = 1e-3, so the test can tell the two apart.
    let e: f64 = 1e-3;
    let renormalised = (1.0 - e) / (1.0 + e) * -e.ln();
    let got = kl_divergence(&p, &q, 1, 2, e).unwrap();
    assert!((got - renormalised).abs() > 5e-3, "{got} vs {renormalised}");
    assert_close(PAPER_EPS, 1e-12, 0.0, "paper eps");
}

#[test]
fn kl_of_identical_and_rescaled_grids_is_zero() {
    let mut rng = Rng(1);
    for _ in 0..20 {
        let p = random_grid(&mut rng, 35, 0.4);
        assert_eq!(kl_divergence(&p, &p, 7, 5, PAPER_EPS).unwrap(), 0.0);
        let scaled: Vec<f64> = p.iter().map(|x| x * 37.5).collect();
        assert!(kl_divergence(&p, &scaled, 7, 5, PAPER_EPS).unwrap().abs() < 1e-14);
        assert!(reverse_kl(&p, &scaled, 7, 5, PAPER_EPS).unwrap().abs() < 1e-14);
    }
}

#[test]
fn kl_is_positive_and_asymmetric_on_positive_grids() {
    let mut rng = Rng(2);
    for _ in 0..50 {
        let p: Vec<f64> = (0..24).map(|_| 0.01 + rng.unit()).collect();
        let q: Vec<f64> = (0..24).map(|_| 0.01 + rng.unit()).collect();
        let f = kl_divergence(&p, &q, 6, 4, PAPER_EPS).unwrap();
        let r = reverse_kl(&p, &q, 6, 4, PAPER_EPS).unwrap();
        assert!(f > 0.0 && r > 0.0);
        assert_eq!(r, kl_divergence(&q, &p, 6, 4, PAPER_EPS).unwrap());
        assert!((f - r).abs() > 1e-9, "KL happened to be symmetric: {f} {r}");
    }
}

// ---------------------------------------------------------- paper EMD by hand

#[test]
fn paper_emd_by_hand() {
    // P = [1, 1, 1, 1] quantises to four 255s: sorted counts [0 x 255, 4].
    // Q = [1, 0, 0, 0] -> one 255 and three 0s: sorted [0 x 254, 1, 3].
    // Mean |difference| = (1 + 1) / 256.
    let p = [1.0, 1.0, 1.0, 1.0];
    let q = [1.0, 0.0, 0.0, 0.0];
    assert_eq!(paper_emd(&p, &q, 2, 2).unwrap(), 2.0 / 256.0);
    assert_eq!(paper_emd(&q, &p, 2, 2).unwrap(), 2.0 / 256.0);
    // 1 x 2: [1, 0] vs [1, 1]: counts {0: 1, 255: 1} vs {255: 2}.
    assert_eq!(
        paper_emd(&[1.0, 0.0], &[1.0, 1.0], 2, 1).unwrap(),
        2.0 / 256.0
    );
}

#[test]
fn paper_emd_quantises_by_truncation() {
    use super::paper_emd::u8_count_histogram;
    // max = 255, so v = floor(x): 254.99 -> 254, 127.9 -> 127, 0.5 -> 0.
    let h = u8_count_histogram(
        &[255.0, 127.9, 0.5, 3.0, 254.99, 128.0],
        GridRole::Prediction,
    )
    .unwrap();
    let nonzero: Vec<(usize, u64)> = (0..256).filter(|&k| h[k] > 0).map(|k| (k, h[k])).collect();
    assert_eq!(
        nonzero,
        vec![(0, 1), (3, 1), (127, 1), (128, 1), (254, 1), (255, 1)]
    );
    // k / 255 lands exactly in bin k for every k (as numpy's float64 does).
    let ramp: Vec<f64> = (0..256).map(|k| k as f64 / 255.0).collect();
    let h = u8_count_histogram(&ramp, GridRole::GroundTruth).unwrap();
    assert!(h.iter().all(|&c| c == 1));
}

#[test]
fn paper_emd_ignores_where_the_mass_is() {
    // Same values, different places: the spatial EMD is large, the paper's is 0.
    let mut p = vec![0.0; 100];
    let mut q = vec![0.0; 100];
    p[0] = 1.0;
    p[1] = 0.5;
    q[99] = 1.0;
    q[98] = 0.5;
    assert_eq!(paper_emd(&p, &q, 10, 10).unwrap(), 0.0);
    assert!(emd(&p, &q, 10, 10, 1.0, MANHATTAN) > 17.0);
    // Rescaling does not matter either.
    let scaled: Vec<f64> = p.iter().map(|x| x * 1000.0).collect();
    assert_eq!(paper_emd(&p, &scaled, 10, 10).unwrap(), 0.0);
}

// -------------------------------------------------------- spatial EMD by hand

#[test]
fn emd_one_cell_move_costs_cell_m() {
    let (p, q) = ([1.0, 0.0], [0.0, 1.0]);
    for g in [MANHATTAN, EUCLIDEAN] {
        assert_eq!(emd(&p, &q, 2, 1, 2.0, g), 2.0);
        assert_eq!(emd(&p, &q, 1, 2, 0.25, g), 0.25);
    }
    // Half the mass moves two cells in a 1 x 3 grid... or all of it one
    // cell: shifting [1/2, 1/2, 0] to [0, 1/2, 1/2] costs exactly 1 cell.
    let (p, q) = ([0.5, 0.5, 0.0], [0.0, 0.5, 0.5]);
    assert_eq!(emd(&p, &q, 3, 1, 0.1, MANHATTAN), 0.1);
    assert_close(emd(&p, &q, 3, 1, 0.1, EUCLIDEAN), 0.1, 1e-12, "1x3 euclid");
    // 1 x 5 end to end: 4 cells.
    let mut p = [0.0; 5];
    let mut q = [0.0; 5];
    p[0] = 3.0;
    q[4] = 7.0;
    assert_eq!(emd(&p, &q, 5, 1, 0.5, MANHATTAN), 2.0);
}

#[test]
fn emd_diagonal_2x2_and_3x3_by_hand() {
    let s2 = 2f64.sqrt();
    // 2 x 2, corner to opposite corner: L1 = 2 cells, L2 = sqrt 2 cells.
    let p = [1.0, 0.0, 0.0, 0.0];
    let q = [0.0, 0.0, 0.0, 1.0];
    assert_eq!(emd(&p, &q, 2, 2, 1.5, MANHATTAN), 3.0);
    let e = spatial_emd(&p, &q, 2, 2, 1.5, EUCLIDEAN).unwrap();
    assert_eq!(e.method, EmdMethod::ExactEuclidean);
    assert_close(e.metres, 1.5 * s2, 1e-12, "2x2 euclid");
    let supply = net_supply(&p, &q, 2, 2).unwrap();
    assert_close(
        grid16_cells(&supply, 2, 2).unwrap(),
        s2,
        1e-12,
        "2x2 grid16",
    );

    // 3 x 3: centre spread to the four corners (2 cells L1, sqrt 2 L2) ...
    let mut centre = [0.0; 9];
    centre[4] = 1.0;
    let corners = [1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0];
    assert_eq!(emd(&centre, &corners, 3, 3, 1.0, MANHATTAN), 2.0);
    assert_close(
        emd(&centre, &corners, 3, 3, 1.0, EUCLIDEAN),
        s2,
        1e-12,
        "corners",
    );
    // ... and to all 8 neighbours: (4 * 1 + 4 * 2) / 8 and (4 + 4 sqrt 2) / 8.
    let ring = [1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0];
    assert_eq!(emd(&centre, &ring, 3, 3, 1.0, MANHATTAN), 1.5);
    let expected = (4.0 + 4.0 * s2) / 8.0;
    assert_close(
        emd(&centre, &ring, 3, 3, 1.0, EUCLIDEAN),
        expected,
        1e-12,
        "ring",
    );
    let supply = net_supply(&centre, &ring, 3, 3).unwrap();
    assert_close(
        grid16_cells(&supply, 3, 3).unwrap(),
        expected,
        1e-12,
        "ring grid16",
    );
}

#[test]
fn emd_method_labels() {
    let p = [1.0, 0.0, 0.0, 0.0];
    let q = [0.0, 0.0, 0.0, 1.0];
    let m = spatial_emd(&p, &q, 2, 2, 1.0, GroundDistance::default()).unwrap();
    assert_eq!(m.method, EmdMethod::ExactManhattan);
    assert_eq!(
        format!("{m:.3}"),
        "2.000 m (exact, Manhattan ground distance)"
    );
    assert!(m.method.is_exact());
    let approx = SpatialEmd {
        metres: 1.0,
        method: EmdMethod::GridGraph16Euclidean,
        bound_m: 0.03,
    };
    assert!(approx.to_string().contains("APPROXIMATE"));
    assert!(!approx.method.is_exact());
    assert_eq!(approx.method.ground_distance(), EUCLIDEAN);
}

// ------------------------------------------------------------------ invariants

#[test]
fn emd_of_identical_is_zero_and_emd_is_symmetric() {
    let mut rng = Rng(3);
    for case in 0..40 {
        let (w, h) = (1 + case % 9, 1 + (case * 7) % 8);
        let p = random_grid(&mut rng, w * h, 0.5);
        let q = random_grid(&mut rng, w * h, 0.5);
        for g in [MANHATTAN, EUCLIDEAN] {
            assert_eq!(emd(&p, &p, w, h, 0.3, g), 0.0);
            let scaled: Vec<f64> = p.iter().map(|x| x * 4.0).collect();
            assert_eq!(emd(&p, &scaled, w, h, 0.3, g), 0.0);
            let (a, b) = (emd(&p, &q, w, h, 0.3, g), emd(&q, &p, w, h, 0.3, g));
            assert_close(a, b, 1e-9 * a.max(1.0), "symmetry");
        }
    }
}

#[test]
fn emd_triangle_inequality() {
    let mut rng = Rng(4);
    for case in 0..25 {
        let (w, h) = (2 + case % 7, 2 + (case * 3) % 6);
        let a = random_grid(&mut rng, w * h, 0.3);
        let b = random_grid(&mut rng, w * h, 0.6);
        let c = random_grid(&mut rng, w * h, 0.3);
        for g in [MANHATTAN, EUCLIDEAN] {
            let ab = emd(&a, &b, w, h, 1.0, g);
            let bc = emd(&b, &c, w, h, 1.0, g);
            let ac = emd(&a, &c, w, h, 1.0, g);
            assert!(ac <= ab + bc + 1e-6, "{g:?}: {ac} > {ab} + {bc}");
        }
    }
}

#[test]
fn translation_by_k_cells_costs_k_cells() {
    let mut rng = Rng(5);
    let (w, h) = (14, 11);
    for (kx, ky) in [
        (1i64, 0i64),
        (0, 3),
        (4, 0),
        (2, 2),
        (-3, 1),
        (3, -4),
        (-5, -2),
    ] {
        // Random blob in the middle, shifted copy stays inside the grid.
        let mut p = vec![0.0; w * h];
        let mut q = vec![0.0; w * h];
        for r in 5..8 {
            for c in 5..9 {
                let v = if rng.unit() < 0.2 { 0.0 } else { rng.unit() };
                p[r * w + c] = v;
                let (tr, tc) = ((r as i64 + ky) as usize, (c as i64 + kx) as usize);
                q[tr * w + tc] = v;
            }
        }
        let cell_m = 0.2;
        let l1 = (kx.abs() + ky.abs()) as f64 * cell_m;
        let l2 = ((kx * kx + ky * ky) as f64).sqrt() * cell_m;
        assert_close(emd(&p, &q, w, h, cell_m, MANHATTAN), l1, 1e-12, "L1 shift");
        let e = spatial_emd(&p, &q, w, h, cell_m, EUCLIDEAN).unwrap();
        assert_eq!(e.method, EmdMethod::ExactEuclidean);
        assert_close(e.metres, l2, 1e-6 * cell_m, "L2 shift");
    }
    // Along a move of the 16-neighbour graph the approximation is exact.
    let mut p = vec![0.0; w * h];
    let mut q = vec![0.0; w * h];
    p[3 * w + 2] = 1.0;
    q[4 * w + 4] = 1.0; // (dx, dy) = (2, 1)
    let supply = net_supply(&p, &q, w, h).unwrap();
    assert_close(
        grid16_cells(&supply, w, h).unwrap(),
        5f64.sqrt(),
        1e-12,
        "(2,1) move",
    );
}

#[test]
fn manhattan_dominates_euclidean_and_grid16_is_bounded() {
    let mut rng = Rng(6);
    for case in 0..30 {
        let (w, h) = (3 + case % 8, 2 + (case * 5) % 9);
        let p = random_grid(&mut rng, w * h, 0.4);
        let q = random_grid(&mut rng, w * h, 0.4);
        let l1 = emd(&p, &q, w, h, 1.0, MANHATTAN);
        let exact = spatial_emd(&p, &q, w, h, 1.0, EUCLIDEAN).unwrap();
        assert_eq!(exact.method, EmdMethod::ExactEuclidean);
        let l2 = exact.metres;
        // L2 <= L1 <= sqrt(2) L2 pointwise, hence for the EMD.
        assert!(
            l2 <= l1 + 1e-9 && l1 <= 2f64.sqrt() * l2 + 1e-9,
            "{l1} {l2}"
        );
        let supply = net_supply(&p, &q, w, h).unwrap();
        let g16 = grid16_cells(&supply, w, h).unwrap();
        assert!(g16 >= l2 - 1e-6, "grid16 {g16} below exact {l2}");
        assert!(
            g16 <= GRID16_MAX_OVERESTIMATE * l2 + 1e-6,
            "grid16 {g16} vs {l2}"
        );
        assert!(g16 <= l1 + 1e-9);
    }
}

#[test]
fn manhattan_is_bounded_below_by_marginal_transport() {
    // Moving mass costs at least the 1-D transport of each marginal.
    let mut rng = Rng(7);
    for case in 0..20 {
        let (w, h) = (2 + case % 10, 2 + (case * 3) % 10);
        let p = random_grid(&mut rng, w * h, 0.5);
        let q = random_grid(&mut rng, w * h, 0.5);
        let (px, py) = marginals(&p, w, h);
        let (qx, qy) = marginals(&q, w, h);
        let bound = w1_1d(&px, &qx) + w1_1d(&py, &qy);
        assert!(emd(&p, &q, w, h, 1.0, MANHATTAN) >= bound - 1e-9);
    }
}

#[test]
fn one_dimensional_grids_match_the_cdf_formula() {
    let mut rng = Rng(8);
    for n in [2usize, 3, 17, 120, 400] {
        let p = random_grid(&mut rng, n, 0.3);
        let q = random_grid(&mut rng, n, 0.7);
        let expected = w1_1d(&p, &q) * 0.05;
        assert_close(emd(&p, &q, n, 1, 0.05, MANHATTAN), expected, 1e-9, "row");
        assert_close(emd(&p, &q, 1, n, 0.05, MANHATTAN), expected, 1e-9, "column");
        assert_close(
            emd(&p, &q, n, 1, 0.05, EUCLIDEAN),
            expected,
            1e-6 * 0.05,
            "row L2",
        );
    }
}

#[test]
fn product_distributions_match_sum_of_marginal_transports() {
    // For P = px (x) py and Q = qx (x) qy, the L1 EMD is exactly
    // W1(px, qx) + W1(py, qy): the lower bound above is attained by the
    // product of the two 1-D optimal plans.
    let mut rng = Rng(9);
    for (w, h) in [(5usize, 4usize), (23, 17), (60, 45)] {
        let (px, py) = (random_grid(&mut rng, w, 0.2), random_grid(&mut rng, h, 0.2));
        let (qx, qy) = (random_grid(&mut rng, w, 0.5), random_grid(&mut rng, h, 0.1));
        let outer = |x: &[f64], y: &[f64]| -> Vec<f64> {
            y.iter()
                .flat_map(|&b| x.iter().map(move |&a| a * b))
                .collect()
        };
        let (p, q) = (outer(&px, &py), outer(&qx, &qy));
        let expected = (w1_1d(&px, &qx) + w1_1d(&py, &qy)) * 0.1;
        assert_close(emd(&p, &q, w, h, 0.1, MANHATTAN), expected, 1e-9, "product");
    }
}

#[test]
fn grid_graph_matches_bipartite_manhattan_transport() {
    // Two different formulations solved by the same simplex: the grid graph
    // with transit nodes, and the direct bipartite problem with |dx| + |dy|.
    let mut rng = Rng(10);
    for case in 0..60 {
        let (w, h) = (1 + case % 11, 1 + (case * 7) % 10);
        let p = random_grid(&mut rng, w * h, 0.6);
        let q = random_grid(&mut rng, w * h, 0.3);
        let supply = net_supply(&p, &q, w, h).unwrap();
        let grid = manhattan_grid_cells(&supply, w, h).unwrap();
        let direct = bipartite_cells(&supply, w, PairCost::Manhattan).unwrap();
        assert_eq!(grid, direct, "case {case} ({w} x {h})");
    }
}

#[test]
fn grid_solutions_carry_optimality_certificates() {
    let mut rng = Rng(11);
    for (w, h) in [(1usize, 9usize), (8, 1), (6, 5), (13, 9), (30, 20)] {
        let p = random_grid(&mut rng, w * h, 0.2);
        let q = random_grid(&mut rng, w * h, 0.8);
        let supply = net_supply(&p, &q, w, h).unwrap();
        let problem = manhattan_grid_problem(&supply, w, h);
        assert_certified_optimal(&problem, &problem.solve().unwrap());
        let (problem, _) = grid16_problem(&supply, w, h);
        assert_certified_optimal(&problem, &problem.solve().unwrap());
    }
}

#[test]
fn large_euclidean_supports_fall_back_to_grid16() {
    // 70 x 70: left half vs right half gives 2450 x 2450 > 4e6 pairs.
    let (w, h) = (70, 70);
    let p: Vec<f64> = (0..w * h)
        .map(|i| if i % w < 35 { 1.0 } else { 0.0 })
        .collect();
    let q: Vec<f64> = (0..w * h)
        .map(|i| if i % w >= 35 { 1.0 } else { 0.0 })
        .collect();
    const { assert!(2450 * 2450 > EXACT_EUCLIDEAN_MAX_ARCS) };
    let e = spatial_emd(&p, &q, w, h, 0.1, EUCLIDEAN).unwrap();
    assert_eq!(e.method, EmdMethod::GridGraph16Euclidean);
    // Exact value is a shift by 35 cells to the right: 3.5 m, and that is a
    // straight move of the graph, so the approximation is exact here.
    assert_close(e.metres, 3.5, 1e-9, "half shift");
    assert_close(
        emd(&p, &q, w, h, 0.1, MANHATTAN),
        3.5,
        1e-12,
        "half shift L1",
    );
}

#[test]
fn grid16_bound_constant_is_tight() {
    let formula = 1.0 / (0.5f64.atan() / 2.0).cos();
    assert_close(GRID16_MAX_OVERESTIMATE, formula, 1e-15, "formula");
    // Shortest paths on the 16-neighbour graph from the origin of a 41 x 41
    // window (Bellman-Ford), compared with Euclidean distance.
    let n = 41i64;
    let mut dist = vec![f64::INFINITY; (n * n) as usize];
    dist[0] = 0.0;
    loop {
        let mut changed = false;
        for y in 0..n {
            for x in 0..n {
                let d = dist[(y * n + x) as usize];
                if d.is_infinite() {
                    continue;
                }
                for &(dx, dy) in &MOVES_16 {
                    let (tx, ty) = (x + dx, y + dy);
                    if (0..n).contains(&tx) && (0..n).contains(&ty) {
                        let nd = d + ((dx * dx + dy * dy) as f64).sqrt();
                        let t = (ty * n + tx) as usize;
                        if nd < dist[t] - 1e-12 {
                            dist[t] = nd;
                            changed = true;
                        }
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
    let mut worst = 1.0f64;
    for y in 0..n {
        for x in 0..n {
            if x + y > 0 {
                let ratio = dist[(y * n + x) as usize] / ((x * x + y * y) as f64).sqrt();
                assert!((1.0 - 1e-12..=GRID16_MAX_OVERESTIMATE + 1e-12).contains(&ratio));
                worst = worst.max(ratio);
            }
        }
    }
    // Attained (to within 1e-4) by displacements near the worst angle.
    assert!(worst > GRID16_MAX_OVERESTIMATE - 1e-4, "worst {worst}");
}

#[test]
fn f32_and_f64_inputs_agree_and_cell_size_scales_linearly() {
    let mut rng = Rng(12);
    let p: Vec<f32> = (0..48).map(|_| (rng.unit() * 8.0).floor() as f32).collect();
    let q: Vec<f32> = (0..48).map(|_| (rng.unit() * 8.0).floor() as f32).collect();
    let p64: Vec<f64> = p.iter().map(|&x| f64::from(x)).collect();
    let q64: Vec<f64> = q.iter().map(|&x| f64::from(x)).collect();
    let a = spatial_emd(&p, &q, 8, 6, 1.0, MANHATTAN).unwrap().metres;
    assert_eq!(a, emd(&p64, &q64, 8, 6, 1.0, MANHATTAN));
    assert_eq!(
        kl_divergence(&p, &q64, 8, 6, PAPER_EPS).unwrap(),
        kl_divergence(&p64, &q, 8, 6, PAPER_EPS).unwrap()
    );
    assert_eq!(
        paper_emd(&p, &q, 8, 6).unwrap(),
        paper_emd(&p64, &q64, 8, 6).unwrap()
    );
    let b = spatial_emd(&p, &q, 8, 6, 0.25, MANHATTAN).unwrap().metres;
    assert_close(b, a * 0.25, 1e-15, "cell size");
}

#[test]
fn emd_is_at_most_the_grid_diameter() {
    let mut rng = Rng(13);
    for case in 0..20 {
        let (w, h) = (2 + case % 6, 2 + case % 5);
        let p = random_grid(&mut rng, w * h, 0.5);
        let q = random_grid(&mut rng, w * h, 0.5);
        let l1 = emd(&p, &q, w, h, 1.0, MANHATTAN);
        assert!(l1 > 0.0 && l1 <= (w + h - 2) as f64 + 1e-12);
    }
}

// ---------------------------------------------------------------------- errors

#[test]
fn errors_name_the_problem() {
    let ok = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let err = spatial_emd(&ok, &ok[..4], 3, 2, 1.0, MANHATTAN).unwrap_err();
    assert_eq!(
        err,
        MetricsError::SizeMismatch {
            width: 3,
            height: 2,
            p_len: 6,
            q_len: 4
        }
    );
    assert_eq!(
        err.to_string(),
        "size mismatch: a grid of width 3 x height 2 needs 6 cells, \
         but P (ground truth) has 6 and Q (prediction) has 4"
    );
    assert!(matches!(
        kl_divergence(&ok, &ok, 2, 2, PAPER_EPS),
        Err(MetricsError::SizeMismatch { .. })
    ));
    assert!(paper_emd(&ok, &ok, usize::MAX, 2).is_err());

    let mut bad = ok;
    bad[5] = -0.5; // row 1, col 2 in a 3-wide grid
    let err = paper_emd(&ok, &bad, 3, 2).unwrap_err();
    assert_eq!(
        err.to_string(),
        "Q (prediction) has a negative value -0.5 at (row 1, col 2)"
    );
    bad[5] = f64::NAN;
    bad[1] = f64::INFINITY;
    let err = kl_divergence(&bad, &ok, 3, 2, PAPER_EPS).unwrap_err();
    assert_eq!(
        err.to_string(),
        "P (ground truth) has a non-finite value inf at (row 0, col 1)"
    );

    let zeros = [0.0; 6];
    let err = spatial_emd(&zeros, &ok, 3, 2, 1.0, EUCLIDEAN).unwrap_err();
    assert_eq!(
        err,
        MetricsError::EmptyDistribution {
            grid: GridRole::GroundTruth
        }
    );
    assert!(err.to_string().contains("P (ground truth) is empty"));
    assert!(matches!(
        reverse_kl(&ok, &zeros, 3, 2, PAPER_EPS),
        Err(MetricsError::EmptyDistribution {
            grid: GridRole::Prediction
        })
    ));
    assert!(paper_emd(&ok, &zeros, 3, 2).is_err());
    assert!(spatial_emd::<f64, f64>(&[], &[], 0, 0, 1.0, MANHATTAN).is_err());

    for cell_m in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            spatial_emd(&ok, &ok, 3, 2, cell_m, MANHATTAN),
            Err(MetricsError::InvalidParameter { name: "cell_m", .. })
        ));
    }
    for eps in [0.0, -1e-12, f64::NAN] {
        assert!(matches!(
            kl_divergence(&ok, &ok, 3, 2, eps),
            Err(MetricsError::InvalidParameter { name: "eps", .. })
        ));
    }
}

// ------------------------------------------------------------------ coarsening

#[test]
fn coarsened_emd_of_two_impulses_by_hand() {
    // P at cell 0, Q at cell 3 of a 4 x 1 strip, blocks of 2 x 2 (the strip
    // padded with an empty row): the coarse masses sit at the block centres
    // (0.5, 0.5) and (2.5, 0.5), 2 cells apart; each impulse is 1 cell (L1)
    // from its centre, so the bound is 2 cells, and the exact EMD (3 cells)
    // is inside it.
    let p = [1.0, 0.0, 0.0, 0.0];
    let q = [0.0, 0.0, 0.0, 1.0];
    let c = spatial_emd_coarsened(&p, &q, 4, 1, 0.5, MANHATTAN, 2).unwrap();
    assert_close(c.metres, 1.0, 1e-12, "coarse EMD");
    assert_close(c.bound_m, 1.0, 1e-9, "bound");
    assert_eq!(c.method, EmdMethod::CoarseManhattan { block: 2 });
    assert!(!c.method.is_exact());
    assert_eq!(c.method.ground_distance(), MANHATTAN);
    let exact = emd(&p, &q, 4, 1, 0.5, MANHATTAN);
    assert!((exact - c.metres).abs() <= c.bound_m);
    assert_eq!(
        format!("{c:.2}"),
        "1.00 m ± 1.00 m (APPROXIMATE, Manhattan ground distance between 2x2-cell blocks)"
    );
    // Blocks of one cell are the exact problem.
    let one = spatial_emd_coarsened(&p, &q, 4, 1, 0.5, MANHATTAN, 1).unwrap();
    assert_eq!(one, spatial_emd(&p, &q, 4, 1, 0.5, MANHATTAN).unwrap());
    assert_eq!(one.bound_m, 0.0);
}

#[test]
fn coarsened_emd_is_within_its_bound_of_the_exact_value() {
    let mut rng = Rng(7);
    let (w, h) = (23, 17);
    for trial in 0..6 {
        let p = random_grid(&mut rng, w * h, 0.3);
        let q = random_grid(&mut rng, w * h, 0.5);
        for ground in [MANHATTAN, EUCLIDEAN] {
            let exact = spatial_emd(&p, &q, w, h, 0.4, ground).unwrap();
            assert!(exact.method.is_exact());
            for block in [2, 3, 4, 6, 23] {
                let c = spatial_emd_coarsened(&p, &q, w, h, 0.4, ground, block).unwrap();
                assert!(
                    (c.metres - exact.metres).abs() <= c.bound_m + 1e-9,
                    "trial {trial} {ground:?} block {block}: {} vs exact {}",
                    c,
                    exact.metres
                );
                // Never looser than the worst case: every cell's mass moved
                // by the block's half-diagonal, for P and Q.
                let worst = 2.0 * (block as f64 - 1.0) * 0.4;
                assert!(c.bound_m <= worst + 1e-9, "{} > {worst}", c.bound_m);
            }
        }
        // Identical maps: coarsening changes nothing, the bound is zero.
        let same = spatial_emd_coarsened(&p, &p, w, h, 0.4, MANHATTAN, 4).unwrap();
        assert_close(same.metres, 0.0, 1e-12, "identical maps");
        assert_close(same.bound_m, 0.0, 1e-12, "identical maps' bound");
    }
}

#[test]
fn grids_over_the_exact_limit_are_coarsened() {
    assert_eq!(spatial::block_to_fit(100, 100, 10_000), 1);
    assert_eq!(spatial::block_to_fit(101, 100, 10_000), 2);
    assert_eq!(spatial::block_to_fit(5000, 5000, EXACT_MAX_CELLS), 20);
    // A map just over the limit: two impulses 200 columns and 10 rows
    // apart, in cells at even positions so that blocks of 2 are exact.
    let side = 257;
    assert!(side * side > EXACT_MAX_CELLS);
    let mut p = vec![0f32; side * side];
    let mut q = vec![0f32; side * side];
    p[20 * side + 20] = 1.0;
    q[30 * side + 220] = 1.0;
    let e = spatial_emd(&p, &q, side, side, 0.4, MANHATTAN).unwrap();
    assert_eq!(e.method, EmdMethod::CoarseManhattan { block: 2 });
    assert_close(
        e.bound_m,
        0.8,
        1e-9,
        "two impulses, a cell each from its centre",
    );
    assert_close(e.metres, 210.0 * 0.4, 1e-9, "blocks 105 apart");
    // Invalid cells are still found (and named) on the coarsening path.
    p[7] = f32::NAN;
    assert!(matches!(
        spatial_emd(&p, &q, side, side, 0.4, MANHATTAN),
        Err(MetricsError::NonFiniteValue { row: 0, col: 7, .. })
    ));
}
