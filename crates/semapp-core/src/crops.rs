//! Training crops (seeded sampling, the 8 symmetries of the square) and
//! whole-map assembly from per-crop predictions.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::{Scene, Target};
use crate::grid::Layers;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CropsError {
    #[error("scene \"{scene}\" is {width}x{height} cells, smaller than a {size}x{size} crop")]
    SceneTooSmall {
        scene: String,
        width: usize,
        height: usize,
        size: usize,
    },
    #[error("scene \"{scene}\" has no {target} ground truth")]
    NoTarget { scene: String, target: Target },
    #[error(
        "scene \"{scene}\": only {found} of {wanted} crops with ground-truth mass found in {attempts} attempts"
    )]
    TooFewCrops {
        scene: String,
        found: usize,
        wanted: usize,
        attempts: usize,
    },
    #[error("crop size must be positive and the stride between 1 and the crop size (size {size}, stride {stride})")]
    BadWindow { size: usize, stride: usize },
    #[error("unknown symmetry \"{0}\": use id, rot90, rot180, rot270, fliph, flipv, transpose, antitranspose, all or paper")]
    UnknownSymmetry(String),
    #[error("prediction for a {size}x{size} crop has shape [{c}, {h}, {w}], expected [{expect_c}, {size}, {size}]")]
    PredictionShape {
        size: usize,
        c: usize,
        h: usize,
        w: usize,
        expect_c: usize,
    },
    #[error("{len} weights for a {size}x{size} crop")]
    WeightsShape { size: usize, len: usize },
}

type Result<T> = std::result::Result<T, CropsError>;

/// The 8 symmetries of the square (the dihedral group D4), named as NumPy
/// would produce them: `Rot90` is `np.rot90` (counter-clockwise), `FlipH` is
/// `np.fliplr`, `FlipV` is `np.flipud`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Symmetry {
    Identity,
    Rot90,
    Rot180,
    Rot270,
    FlipH,
    FlipV,
    Transpose,
    AntiTranspose,
}

impl Symmetry {
    pub const ALL: [Symmetry; 8] = [
        Symmetry::Identity,
        Symmetry::Rot90,
        Symmetry::Rot180,
        Symmetry::Rot270,
        Symmetry::FlipH,
        Symmetry::FlipV,
        Symmetry::Transpose,
        Symmetry::AntiTranspose,
    ];

    /// The paper's augmentation: each crop as is, rotated three times, and
    /// flipped up-down and left-right (6 samples per crop).
    pub const PAPER: [Symmetry; 6] = [
        Symmetry::Identity,
        Symmetry::Rot90,
        Symmetry::Rot180,
        Symmetry::Rot270,
        Symmetry::FlipV,
        Symmetry::FlipH,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Symmetry::Identity => "id",
            Symmetry::Rot90 => "rot90",
            Symmetry::Rot180 => "rot180",
            Symmetry::Rot270 => "rot270",
            Symmetry::FlipH => "fliph",
            Symmetry::FlipV => "flipv",
            Symmetry::Transpose => "transpose",
            Symmetry::AntiTranspose => "antitranspose",
        }
    }

    /// Parses a comma-separated list of names, or `all` / `paper` / `none`.
    pub fn parse_list(spec: &str) -> Result<Vec<Symmetry>> {
        match spec.trim() {
            "all" => return Ok(Self::ALL.to_vec()),
            "paper" => return Ok(Self::PAPER.to_vec()),
            "none" => return Ok(vec![Symmetry::Identity]),
            _ => {}
        }
        let mut out = Vec::new();
        for part in spec.split(',').map(str::trim) {
            let s = Self::ALL
                .into_iter()
                .find(|s| s.name() == part)
                .ok_or_else(|| CropsError::UnknownSymmetry(part.into()))?;
            if !out.contains(&s) {
                out.push(s);
            }
        }
        Ok(out)
    }

    pub fn inverse(self) -> Symmetry {
        match self {
            Symmetry::Rot90 => Symmetry::Rot270,
            Symmetry::Rot270 => Symmetry::Rot90,
            other => other,
        }
    }

    fn swaps_axes(self) -> bool {
        matches!(
            self,
            Symmetry::Rot90 | Symmetry::Rot270 | Symmetry::Transpose | Symmetry::AntiTranspose
        )
    }

    /// Input (row, col) that lands at output (i, j), for an input of `h x w`.
    #[inline]
    fn source(self, i: usize, j: usize, h: usize, w: usize) -> (usize, usize) {
        match self {
            Symmetry::Identity => (i, j),
            Symmetry::Rot90 => (j, w - 1 - i),
            Symmetry::Rot180 => (h - 1 - i, w - 1 - j),
            Symmetry::Rot270 => (h - 1 - j, i),
            Symmetry::FlipH => (i, w - 1 - j),
            Symmetry::FlipV => (h - 1 - i, j),
            Symmetry::Transpose => (j, i),
            Symmetry::AntiTranspose => (h - 1 - j, w - 1 - i),
        }
    }

    /// Applies the symmetry to every channel.
    pub fn apply(self, layers: &Layers) -> Layers {
        if self == Symmetry::Identity {
            return layers.clone();
        }
        let (h, w) = (layers.height(), layers.width());
        let (oh, ow) = if self.swaps_axes() { (w, h) } else { (h, w) };
        let mut out = Layers::zeros(layers.channels(), ow, oh);
        for c in 0..layers.channels() {
            let src = layers.channel(c);
            let dst = out.channel_mut(c);
            for i in 0..oh {
                for j in 0..ow {
                    let (r, k) = self.source(i, j, h, w);
                    dst[i * ow + j] = src[r * w + k];
                }
            }
        }
        out
    }
}

/// A square window of `size` cells whose top-left cell is (`col`, `row`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CropWindow {
    pub col: usize,
    pub row: usize,
    pub size: usize,
}

/// One training sample: semantic input and target(s), same symmetry applied.
#[derive(Debug, Clone, PartialEq)]
pub struct Crop {
    pub input: Layers,
    pub target: Layers,
    pub window: CropWindow,
    pub symmetry: Symmetry,
}

/// Seeded sampling of training windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CropSampler {
    /// Crop side in cells (the paper: 64).
    pub size: usize,
    /// Windows per scene (the paper: 300).
    pub per_scene: usize,
    /// A window is kept when its ground-truth mass exceeds this fraction of
    /// the scene's (0: any window someone crossed; negative: every window).
    pub min_mass: f64,
    pub seed: u64,
}

impl Default for CropSampler {
    fn default() -> Self {
        Self {
            size: 64,
            per_scene: 300,
            min_mass: 0.0,
            seed: 0,
        }
    }
}

/// A seed for one scene, derived from the sampler seed and the scene name so
/// that adding or reordering scenes does not change the other scenes' crops.
pub(crate) fn scene_seed(seed: u64, name: &str) -> u64 {
    // FNV-1a: stable across platforms and Rust versions, unlike DefaultHasher.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ seed;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl CropSampler {
    /// Draws `per_scene` windows uniformly among those fully inside the map
    /// whose `target` mass is above `min_mass` of the scene total.
    pub fn sample(&self, scene: &Scene, target: Target) -> Result<Vec<CropWindow>> {
        let name = &scene.meta.name;
        let grid = scene.target(target).ok_or_else(|| CropsError::NoTarget {
            scene: name.clone(),
            target,
        })?;
        let (w, h, s) = (grid.width(), grid.height(), self.size);
        if s == 0 || w < s || h < s {
            return Err(CropsError::SceneTooSmall {
                scene: name.clone(),
                width: w,
                height: h,
                size: s,
            });
        }
        // Summed-area table: O(1) mass of any window.
        let mut sat = vec![0f64; (w + 1) * (h + 1)];
        for r in 0..h {
            let mut row_sum = 0f64;
            for c in 0..w {
                row_sum += grid.get(c, r).abs() as f64;
                sat[(r + 1) * (w + 1) + c + 1] = sat[r * (w + 1) + c + 1] + row_sum;
            }
        }
        let total = sat[h * (w + 1) + w];
        let mass = |c: usize, r: usize| {
            sat[(r + s) * (w + 1) + c + s] - sat[r * (w + 1) + c + s] - sat[(r + s) * (w + 1) + c]
                + sat[r * (w + 1) + c]
        };
        let threshold = self.min_mass * total;
        let mut rng = ChaCha8Rng::seed_from_u64(scene_seed(self.seed, name));
        let mut out = Vec::with_capacity(self.per_scene);
        let attempts = self.per_scene * 50 + 1000;
        for _ in 0..attempts {
            if out.len() == self.per_scene {
                break;
            }
            let col = rng.random_range(0..=w - s);
            let row = rng.random_range(0..=h - s);
            if mass(col, row) > threshold {
                out.push(CropWindow { col, row, size: s });
            }
        }
        if out.len() < self.per_scene {
            return Err(CropsError::TooFewCrops {
                scene: name.clone(),
                found: out.len(),
                wanted: self.per_scene,
                attempts,
            });
        }
        Ok(out)
    }
}

/// Cuts the window from the scene's semantics and targets and applies `symmetry` to both.
pub fn extract(
    scene: &Scene,
    window: CropWindow,
    targets: &[Target],
    symmetry: Symmetry,
) -> Result<Crop> {
    let CropWindow { col, row, size } = window;
    let input = scene.semantics.window(col, row, size, size);
    let mut grids = Vec::with_capacity(targets.len());
    for &t in targets {
        let g = scene.target(t).ok_or_else(|| CropsError::NoTarget {
            scene: scene.meta.name.clone(),
            target: t,
        })?;
        grids.push(g.window(col, row, size, size));
    }
    let target = Layers::stack(&grids).unwrap_or_else(|| Layers::zeros(0, size, size));
    Ok(Crop {
        input: symmetry.apply(&input),
        target: symmetry.apply(&target),
        window,
        symmetry,
    })
}

/// Every window of `sampler` under every symmetry in `symmetries`.
pub fn training_crops(
    scene: &Scene,
    sampler: &CropSampler,
    targets: &[Target],
    symmetries: &[Symmetry],
) -> Result<Vec<Crop>> {
    let primary = *targets.first().unwrap_or(&Target::Occupancy);
    let windows = sampler.sample(scene, primary)?;
    let mut out = Vec::with_capacity(windows.len() * symmetries.len());
    for w in windows {
        for &s in symmetries {
            out.push(extract(scene, w, targets, s)?);
        }
    }
    Ok(out)
}

/// Window origins along one axis of length `n`: every `stride` cells, plus a
/// last window flush with the far edge, so every cell is covered.
fn axis_starts(n: usize, size: usize, stride: usize) -> Vec<usize> {
    if n <= size {
        return vec![0];
    }
    let last = n - size;
    let mut v: Vec<usize> = (0..=last).step_by(stride).collect();
    if v.last() != Some(&last) {
        v.push(last);
    }
    v
}

/// Deterministic sliding windows covering every cell of a `width x height`
/// map (which must be at least `size` in both directions: see [`pad_to`]).
pub fn sliding_windows(
    width: usize,
    height: usize,
    size: usize,
    stride: usize,
) -> Result<Vec<CropWindow>> {
    if size == 0 || stride == 0 || stride > size {
        return Err(CropsError::BadWindow { size, stride });
    }
    let cols = axis_starts(width, size, stride);
    let rows = axis_starts(height, size, stride);
    Ok(rows
        .iter()
        .flat_map(|&row| cols.iter().map(move |&col| CropWindow { col, row, size }))
        .collect())
}

/// The paper's whole-map prediction: `n` uniformly random windows (the
/// authors used 200 for the ViT). Cells no window covers stay 0 in the
/// assembled map (see [`MapAssembler::coverage`]).
pub fn random_windows(
    width: usize,
    height: usize,
    size: usize,
    n: usize,
    seed: u64,
) -> Vec<CropWindow> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| CropWindow {
            col: rng.random_range(0..=width.saturating_sub(size)),
            row: rng.random_range(0..=height.saturating_sub(size)),
            size,
        })
        .collect()
}

/// Zero-pads `layers` on the right and bottom to at least `size x size`, so
/// maps smaller than a crop can still be predicted (cropped back after).
pub fn pad_to(layers: &Layers, size: usize) -> Layers {
    let (w, h) = (layers.width(), layers.height());
    if w >= size && h >= size {
        return layers.clone();
    }
    pad_to_shape(layers, w.max(size), h.max(size))
}

/// `layers` in the top-left corner of `pw x ph` cells (at least its own
/// size), the rest empty.
pub(crate) fn pad_to_shape(layers: &Layers, pw: usize, ph: usize) -> Layers {
    let (w, h) = (layers.width(), layers.height());
    let mut out = Layers::zeros(layers.channels(), pw, ph);
    for c in 0..layers.channels() {
        let src = layers.channel(c);
        let dst = out.channel_mut(c);
        for r in 0..h {
            dst[r * pw..r * pw + w].copy_from_slice(&src[r * w..(r + 1) * w]);
        }
    }
    out
}

/// Weights of a window's cells that fall towards its edges, where a window
/// sees least of the cell's surroundings: `t(r) t(k)` with
/// `t(x) = sin(pi (x + 1/2) / size)`, positive everywhere, 1 at the centre.
pub fn taper_weights(size: usize) -> Vec<f32> {
    let t: Vec<f64> = (0..size)
        .map(|x| (std::f64::consts::PI * (x as f64 + 0.5) / size as f64).sin())
        .collect();
    t.iter()
        .flat_map(|&a| t.iter().map(move |&b| (a * b) as f32))
        .collect()
}

/// Accumulates per-crop predictions and averages them where crops overlap.
#[derive(Debug, Clone)]
pub struct MapAssembler {
    channels: usize,
    width: usize,
    height: usize,
    sum: Vec<f64>,
    weight: Vec<f64>,
}

impl MapAssembler {
    pub fn new(channels: usize, width: usize, height: usize) -> Self {
        Self {
            channels,
            width,
            height,
            sum: vec![0.0; channels * width * height],
            weight: vec![0.0; width * height],
        }
    }

    /// Adds the prediction for `window` (`[channels, size, size]`, unrotated).
    pub fn add(&mut self, window: CropWindow, prediction: &Layers) -> Result<()> {
        self.add_weighted(window, prediction, None)
    }

    /// Adds the prediction for `window`, each of its cells counted with
    /// `weights[r * size + k]` (positive; `None`: all 1) in the weighted mean.
    pub fn add_weighted(
        &mut self,
        window: CropWindow,
        prediction: &Layers,
        weights: Option<&[f32]>,
    ) -> Result<()> {
        let s = window.size;
        if (
            prediction.channels(),
            prediction.height(),
            prediction.width(),
        ) != (self.channels, s, s)
        {
            return Err(CropsError::PredictionShape {
                size: s,
                c: prediction.channels(),
                h: prediction.height(),
                w: prediction.width(),
                expect_c: self.channels,
            });
        }
        if let Some(w) = weights.filter(|w| w.len() != s * s) {
            return Err(CropsError::WeightsShape {
                size: s,
                len: w.len(),
            });
        }
        let n = self.width * self.height;
        for r in 0..s.min(self.height.saturating_sub(window.row)) {
            for k in 0..s.min(self.width.saturating_sub(window.col)) {
                let cell = (window.row + r) * self.width + window.col + k;
                let wt = weights.map_or(1.0, |w| w[r * s + k] as f64);
                self.weight[cell] += wt;
                for c in 0..self.channels {
                    self.sum[c * n + cell] += wt * prediction.channel(c)[r * s + k] as f64;
                }
            }
        }
        Ok(())
    }

    /// Fraction of cells covered by at least one crop.
    pub fn coverage(&self) -> f64 {
        self.weight.iter().filter(|&&c| c > 0.0).count() as f64 / self.weight.len().max(1) as f64
    }

    /// The (weighted) mean prediction per cell (0 where no crop reached).
    pub fn finish(self) -> Layers {
        let n = self.width * self.height;
        let data = (0..self.channels * n)
            .map(|i| {
                let c = self.weight[i % n];
                if c > 0.0 {
                    (self.sum[i] / c) as f32
                } else {
                    0.0
                }
            })
            .collect();
        Layers::from_vec(self.channels, self.width, self.height, data)
            .unwrap_or_else(|| Layers::zeros(self.channels, self.width, self.height))
    }
}

/// Predicts a whole map: pads it to the crop size if needed, runs `predict`
/// on every window (a batch of crops at a time is up to the caller), and
/// averages the overlaps. `predict` returns `[out_channels, size, size]`.
pub fn assemble(
    input: &Layers,
    windows: &[CropWindow],
    out_channels: usize,
    mut predict: impl FnMut(&Layers) -> Layers,
) -> Result<(Layers, f64)> {
    let size = windows.first().map_or(1, |w| w.size);
    let padded = pad_to(input, size);
    let mut asm = MapAssembler::new(out_channels, padded.width(), padded.height());
    for &w in windows {
        let crop = padded.window(w.col, w.row, w.size, w.size);
        asm.add(w, &predict(&crop))?;
    }
    let coverage = asm.coverage();
    let full = asm.finish();
    let out = if (full.width(), full.height()) == (input.width(), input.height()) {
        full
    } else {
        full.window(0, 0, input.width(), input.height())
    };
    Ok((out, coverage))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{Provenance, SceneMeta};
    use crate::grid::Grid;
    use crate::semantics::ClassSet;

    fn ramp(c: usize, w: usize, h: usize) -> Layers {
        Layers::from_vec(c, w, h, (0..c * w * h).map(|i| i as f32).collect()).unwrap()
    }

    fn scene(w: usize, h: usize, occ: Grid) -> Scene {
        let set = ClassSet::ynet5();
        Scene {
            meta: SceneMeta {
                name: "s".into(),
                cell_m: 0.4,
                width: w,
                height: h,
                track_count: None,
                class_set: set.clone(),
                provenance: Provenance::default(),
            },
            semantics: ramp(set.len(), w, h),
            occupancy: Some(occ),
            dwell: None,
            stops: None,
            speed: None,
            reference: None,
        }
    }

    #[test]
    fn symmetries_match_numpy_and_form_a_group() {
        // [[0, 1, 2], [3, 4, 5]]
        let m = ramp(1, 3, 2);
        assert_eq!(Symmetry::Rot90.apply(&m).data(), &[2., 5., 1., 4., 0., 3.]);
        assert_eq!(Symmetry::FlipH.apply(&m).data(), &[2., 1., 0., 5., 4., 3.]);
        assert_eq!(Symmetry::FlipV.apply(&m).data(), &[3., 4., 5., 0., 1., 2.]);
        assert_eq!(
            Symmetry::Transpose.apply(&m).data(),
            &[0., 3., 1., 4., 2., 5.]
        );
        let sq = ramp(2, 4, 4);
        for s in Symmetry::ALL {
            assert_eq!(s.inverse().apply(&s.apply(&sq)), sq, "{s:?}");
        }
        let r = |l: &Layers| Symmetry::Rot90.apply(l);
        assert_eq!(r(&r(&sq)), Symmetry::Rot180.apply(&sq));
        assert_eq!(r(&r(&r(&r(&sq)))), sq);
        assert_eq!(
            Symmetry::FlipH.apply(&Symmetry::FlipV.apply(&sq)),
            Symmetry::Rot180.apply(&sq)
        );
        // All eight are distinct on a generic square.
        let imgs: Vec<_> = Symmetry::ALL.iter().map(|s| s.apply(&sq)).collect();
        for i in 0..8 {
            for j in i + 1..8 {
                assert_ne!(imgs[i], imgs[j]);
            }
        }
    }

    #[test]
    fn extract_applies_the_same_symmetry_to_input_and_target() {
        let occ = Grid::from_vec(6, 6, (0..36).map(|i| i as f32).collect()).unwrap();
        let sc = scene(6, 6, occ);
        let w = CropWindow {
            col: 1,
            row: 2,
            size: 3,
        };
        for s in Symmetry::ALL {
            let crop = extract(&sc, w, &[Target::Occupancy], s).unwrap();
            let plain = extract(&sc, w, &[Target::Occupancy], Symmetry::Identity).unwrap();
            assert_eq!(crop.input, s.apply(&plain.input));
            assert_eq!(crop.target, s.apply(&plain.target));
        }
    }

    #[test]
    fn sampling_is_seeded_inside_and_has_mass() {
        let mut occ = Grid::zeros(40, 30);
        occ.set(35, 25, 1.0);
        let sc = scene(40, 30, occ);
        let sampler = CropSampler {
            size: 8,
            per_scene: 50,
            min_mass: 0.0,
            seed: 7,
        };
        let a = sampler.sample(&sc, Target::Occupancy).unwrap();
        assert_eq!(a, sampler.sample(&sc, Target::Occupancy).unwrap());
        assert_eq!(a.len(), 50);
        for w in &a {
            assert!(w.col + 8 <= 40 && w.row + 8 <= 30);
            assert!((w.col..w.col + 8).contains(&35) && (w.row..w.row + 8).contains(&25));
        }
        let other = CropSampler {
            seed: 8,
            ..sampler.clone()
        };
        assert_ne!(a, other.sample(&sc, Target::Occupancy).unwrap());
        let big = CropSampler {
            size: 31,
            ..sampler
        };
        assert!(matches!(
            big.sample(&sc, Target::Occupancy),
            Err(CropsError::SceneTooSmall { .. })
        ));
    }

    #[test]
    fn identity_predictor_reproduces_the_input() {
        let input = ramp(3, 23, 17);
        for stride in [1, 4, 8] {
            let windows = sliding_windows(23, 17, 8, stride).unwrap();
            let (out, cov) = assemble(&input, &windows, 3, |c| c.clone()).unwrap();
            assert_eq!(cov, 1.0);
            assert_eq!(out, input, "stride {stride}");
        }
        // A map smaller than the crop is padded and cropped back.
        let small = ramp(2, 5, 3);
        let windows = sliding_windows(8, 8, 8, 8).unwrap();
        let (out, _) = assemble(&small, &windows, 2, |c| c.clone()).unwrap();
        assert_eq!(out, small);
        // Random placement: exact wherever covered.
        let windows = random_windows(23, 17, 8, 40, 1);
        let (out, cov) = assemble(&input, &windows, 3, |c| c.clone()).unwrap();
        assert!(cov > 0.9);
        for (a, b) in out.data().iter().zip(input.data()) {
            assert!(*a == *b || *a == 0.0);
        }
    }

    #[test]
    fn symmetric_predictor_commutes_with_rotation() {
        // A predictor that rotates, predicts (here: scales), and rotates back
        // assembles to the same map as the plain predictor.
        let input = ramp(1, 16, 16);
        let windows = sliding_windows(16, 16, 8, 4).unwrap();
        let plain = assemble(&input, &windows, 1, |c| {
            Layers::from_vec(1, 8, 8, c.data().iter().map(|v| v * 2.0).collect()).unwrap()
        })
        .unwrap()
        .0;
        for s in Symmetry::ALL {
            let rotated = assemble(&input, &windows, 1, |c| {
                let r = s.apply(c);
                let p =
                    Layers::from_vec(1, 8, 8, r.data().iter().map(|v| v * 2.0).collect()).unwrap();
                s.inverse().apply(&p)
            })
            .unwrap()
            .0;
            assert_eq!(rotated, plain);
        }
    }

    #[test]
    fn sliding_windows_cover_edges() {
        let w = sliding_windows(20, 8, 8, 5).unwrap();
        let cols: Vec<usize> = w.iter().map(|w| w.col).collect();
        assert_eq!(cols, [0, 5, 10, 12]);
        assert!(sliding_windows(20, 8, 8, 9).is_err());
        assert_eq!(Symmetry::parse_list("paper").unwrap().len(), 6);
        assert_eq!(
            Symmetry::parse_list("rot90, fliph").unwrap(),
            [Symmetry::Rot90, Symmetry::FlipH]
        );
        assert!(Symmetry::parse_list("rot45").is_err());
    }
}
