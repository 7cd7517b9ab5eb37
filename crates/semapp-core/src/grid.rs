//! Dense 2-D grids and stacks of grids, the common currency of every module.
//!
//! Storage is row-major (C order, `[row][col]`) so that grids map one-to-one
//! onto NumPy arrays of shape `[H, W]` and `[C, H, W]`.

/// A dense `height x width` grid of `f32`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Grid {
    /// A grid filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// A grid of zeros.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self::filled(width, height, 0.0)
    }

    /// Wraps row-major data; `None` when the length does not match.
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == width * height).then_some(Self {
            width,
            height,
            data,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    #[inline]
    pub fn get(&self, col: usize, row: usize) -> f32 {
        self.data[row * self.width + col]
    }

    #[inline]
    pub fn set(&mut self, col: usize, row: usize, value: f32) {
        self.data[row * self.width + col] = value;
    }

    #[inline]
    pub fn add(&mut self, col: usize, row: usize, value: f32) {
        self.data[row * self.width + col] += value;
    }

    /// Sum in f64, so that large grids of small values do not lose mass.
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }

    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(0.0f32, f32::max)
    }

    /// Scales the grid to sum 1; returns `false` (and leaves it) when its mass is zero.
    pub fn normalize_sum(&mut self) -> bool {
        let s = self.sum();
        if s <= 0.0 || !s.is_finite() {
            return false;
        }
        let inv = (1.0 / s) as f32;
        self.data.iter_mut().for_each(|v| *v *= inv);
        true
    }

    /// The sub-grid of `size_w x size_h` cells whose top-left corner is (`col`, `row`).
    pub fn window(&self, col: usize, row: usize, size_w: usize, size_h: usize) -> Grid {
        let mut out = Vec::with_capacity(size_w * size_h);
        for r in row..row + size_h {
            out.extend_from_slice(&self.data[r * self.width + col..r * self.width + col + size_w]);
        }
        Grid {
            width: size_w,
            height: size_h,
            data: out,
        }
    }
}

/// A stack of `channels` grids of equal size, stored `[C, H, W]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Layers {
    channels: usize,
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Layers {
    pub fn zeros(channels: usize, width: usize, height: usize) -> Self {
        Self {
            channels,
            width,
            height,
            data: vec![0.0; channels * width * height],
        }
    }

    /// Wraps `[C, H, W]` data; `None` when the length does not match.
    pub fn from_vec(channels: usize, width: usize, height: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == channels * width * height).then_some(Self {
            channels,
            width,
            height,
            data,
        })
    }

    /// Stacks grids of equal size; `None` when sizes differ or the list is empty.
    pub fn stack(grids: &[Grid]) -> Option<Self> {
        let first = grids.first()?;
        if grids
            .iter()
            .any(|g| g.width != first.width || g.height != first.height)
        {
            return None;
        }
        let mut data = Vec::with_capacity(grids.len() * first.len());
        for g in grids {
            data.extend_from_slice(&g.data);
        }
        Some(Self {
            channels: grids.len(),
            width: first.width,
            height: first.height,
            data,
        })
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.width * self.height;
        &self.data[c * n..(c + 1) * n]
    }

    pub fn channel_mut(&mut self, c: usize) -> &mut [f32] {
        let n = self.width * self.height;
        &mut self.data[c * n..(c + 1) * n]
    }

    /// A copy of channel `c` as a [`Grid`].
    pub fn channel_grid(&self, c: usize) -> Grid {
        Grid {
            width: self.width,
            height: self.height,
            data: self.channel(c).to_vec(),
        }
    }

    /// The same window of every channel.
    pub fn window(&self, col: usize, row: usize, size_w: usize, size_h: usize) -> Layers {
        let mut data = Vec::with_capacity(self.channels * size_w * size_h);
        for c in 0..self.channels {
            let ch = self.channel(c);
            for r in row..row + size_h {
                data.extend_from_slice(&ch[r * self.width + col..r * self.width + col + size_w]);
            }
        }
        Layers {
            channels: self.channels,
            width: size_w,
            height: size_h,
            data,
        }
    }
}

/// Area-weighted resampling along one axis: output cell `k` covers input
/// coordinates `[k * ratio, (k + 1) * ratio)` (in input cells) and receives the
/// overlap-weighted mean of the input cells it covers.
///
/// Returns, for each output index, the list of `(input index, weight)` with
/// weights summing to 1.
pub(crate) fn axis_weights(n_in: usize, n_out: usize, ratio: f64) -> Vec<Vec<(usize, f32)>> {
    (0..n_out)
        .map(|k| {
            let lo = k as f64 * ratio;
            let hi = ((k + 1) as f64 * ratio).min(n_in as f64);
            let mut w = Vec::new();
            let mut i = lo.floor() as usize;
            while (i as f64) < hi && i < n_in {
                let overlap = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
                if overlap > 0.0 {
                    w.push((i, overlap));
                }
                i += 1;
            }
            let total: f64 = w.iter().map(|&(_, o)| o).sum();
            w.into_iter()
                .map(|(i, o)| (i, (o / total) as f32))
                .collect()
        })
        .collect()
}

/// Number of whole output cells of size `out_cell` that fit in `n_in` cells of size `in_cell`.
///
/// A tiny tolerance keeps `n * c / c` from losing a cell to rounding.
pub fn cells_that_fit(n_in: usize, in_cell: f64, out_cell: f64) -> usize {
    ((n_in as f64 * in_cell / out_cell) + 1e-9).floor() as usize
}

/// Area-weighted resampling of a row-major `[H, W]` slice from cells of
/// `in_cell` metres to cells of `out_cell` metres.
///
/// Every output cell is the mean of the input over the output cell's area, so
/// a one-hot class channel becomes the fraction of the cell covered by that
/// class. The output has the whole cells that fit inside the input
/// ([`cells_that_fit`]); partial border cells are dropped rather than
/// extrapolated.
pub fn resample_area(
    src: &[f32],
    width: usize,
    height: usize,
    in_cell: f64,
    out_cell: f64,
) -> Grid {
    let ow = cells_that_fit(width, in_cell, out_cell);
    let oh = cells_that_fit(height, in_cell, out_cell);
    resample_area_to(src, width, height, out_cell / in_cell, ow, oh)
}

/// Like [`resample_area`] with an explicit output size and ratio
/// (output cell size in input cells).
pub fn resample_area_to(
    src: &[f32],
    width: usize,
    height: usize,
    ratio: f64,
    out_w: usize,
    out_h: usize,
) -> Grid {
    debug_assert_eq!(src.len(), width * height);
    let wx = axis_weights(width, out_w, ratio);
    let wy = axis_weights(height, out_h, ratio);
    // Horizontal pass first: it shrinks every row, so the vertical pass is cheap.
    let mut tmp = vec![0f32; height * out_w];
    for r in 0..height {
        let row = &src[r * width..(r + 1) * width];
        let out = &mut tmp[r * out_w..(r + 1) * out_w];
        for (o, weights) in out.iter_mut().zip(&wx) {
            *o = weights.iter().map(|&(i, w)| row[i] * w).sum();
        }
    }
    let mut out = vec![0f32; out_h * out_w];
    for (orow, weights) in wy.iter().enumerate() {
        let dst = &mut out[orow * out_w..(orow + 1) * out_w];
        for &(r, w) in weights {
            let srow = &tmp[r * out_w..(r + 1) * out_w];
            for (d, s) in dst.iter_mut().zip(srow) {
                *d += s * w;
            }
        }
    }
    Grid {
        width: out_w,
        height: out_h,
        data: out,
    }
}

/// Connected components (flood fill) of the indices `0..n` for which
/// `member` holds; `neighbours(i, push)` calls `push` with each neighbour of
/// `i`. Components and their members come in first-seen index order.
pub fn connected_components(
    n: usize,
    member: impl Fn(usize) -> bool,
    mut neighbours: impl FnMut(usize, &mut dyn FnMut(usize)),
) -> Vec<Vec<usize>> {
    let mut seen = vec![false; n];
    let mut out = Vec::new();
    for start in 0..n {
        if seen[start] || !member(start) {
            continue;
        }
        seen[start] = true;
        let mut comp = vec![start];
        let mut k = 0;
        while k < comp.len() {
            let i = comp[k];
            k += 1;
            neighbours(i, &mut |j| {
                if !seen[j] && member(j) {
                    seen[j] = true;
                    comp.push(j);
                }
            });
        }
        out.push(comp);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn components_of_a_row() {
        // 1 1 0 1 on a line: two components, in index order.
        let on = [true, true, false, true];
        let comps = connected_components(
            4,
            |i| on[i],
            |i, push| {
                if i > 0 {
                    push(i - 1);
                }
                if i + 1 < 4 {
                    push(i + 1);
                }
            },
        );
        assert_eq!(comps, vec![vec![0, 1], vec![3]]);
    }

    #[test]
    fn resample_halves_by_averaging_blocks() {
        // 4x2 -> 2x1 with cells twice as large: each output is the mean of a 2x2 block.
        let src = [1.0, 3.0, 5.0, 7.0, 1.0, 3.0, 5.0, 7.0];
        let g = resample_area(&src, 4, 2, 1.0, 2.0);
        assert_eq!((g.width(), g.height()), (2, 1));
        assert_eq!(g.data(), &[2.0, 6.0]);
    }

    #[test]
    fn resample_fractional_overlap_weights_by_area() {
        // 3 cells of 1 m -> 2 cells of 1.5 m: out0 = (a + b/2) / 1.5, out1 = (b/2 + c) / 1.5.
        let src = [0.0, 3.0, 6.0];
        let g = resample_area_to(&src, 3, 1, 1.5, 2, 1);
        assert_eq!(g.width(), 2);
        assert!((g.data()[0] - 1.0).abs() < 1e-6);
        assert!((g.data()[1] - 5.0).abs() < 1e-6);
    }

    #[test]
    fn resample_preserves_mean_and_constants() {
        let src: Vec<f32> = (0..60).map(|i| (i % 7) as f32).collect();
        let g = resample_area(&src, 10, 6, 0.1, 0.2);
        let mean_in: f64 = src.iter().map(|&v| v as f64).sum::<f64>() / 60.0;
        let mean_out = g.sum() / g.len() as f64;
        assert!((mean_in - mean_out).abs() < 1e-5);
        let ones = vec![1.0f32; 77];
        let g = resample_area(&ones, 11, 7, 0.3, 0.7);
        assert!(g.data().iter().all(|&v| (v - 1.0).abs() < 1e-6));
    }

    #[test]
    fn cells_that_fit_is_robust_to_rounding() {
        assert_eq!(cells_that_fit(10, 0.4, 0.4), 10);
        assert_eq!(cells_that_fit(3, 0.1, 0.3), 1);
        assert_eq!(cells_that_fit(7, 1.0, 2.0), 3);
    }

    #[test]
    fn window_and_stack_round_trip() {
        let g = Grid::from_vec(3, 2, vec![0., 1., 2., 3., 4., 5.]).unwrap();
        assert_eq!(g.window(1, 0, 2, 2).data(), &[1., 2., 4., 5.]);
        let l = Layers::stack(&[g.clone(), g.clone()]).unwrap();
        assert_eq!(l.channel_grid(1), g);
        assert_eq!(l.window(1, 1, 2, 1).data(), &[4., 5., 4., 5.]);
    }
}
