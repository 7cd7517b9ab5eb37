//! Whole-map prediction of a map of any size in bounded memory: the
//! sliding windows are taken a strip of window rows at a time, their
//! outputs accumulated into a rolling band of rows, and each finished row
//! written to disk with its prior; the distributions are normalised in a
//! second pass over the file. Memory is a strip of the map, never the map:
//! the result equals [`Predictor::predict_scene`]'s (to float rounding).

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use npyz::WriterBuilder;

use super::{PredictError, Predictor, Result};
use crate::baselines::{BandedPrior, LogSumExp};
use crate::crops::{pad_to_shape, sliding_windows, taper_weights, CropWindow, Symmetry};
use crate::dataset::{SemanticRows, Target};
use crate::grid::Layers;
use crate::io::at;
use crate::objective::{Objective, SPEED_SCALE_MPS};

/// How a map is streamed through the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TiledOptions {
    /// Sliding-window stride in cells.
    pub stride: usize,
    /// Windows per network call.
    pub batch: usize,
    /// Rows of the map held at a time (at least one crop; more rows mean
    /// fewer, larger reads and the same result).
    pub strip_rows: usize,
}

/// What a tiled prediction did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiledSummary {
    pub width: usize,
    pub height: usize,
    /// Windows predicted (each under every test-time view).
    pub windows: usize,
    /// Fraction of the (padded) map's cells some window covered.
    pub coverage: f64,
}

/// How a target's values become its output in the second pass.
#[derive(Debug, Clone, Copy)]
enum Finish {
    /// `exp(v - log-partition)`: a softmax over the whole map.
    Softmax(LogSumExp),
    /// `(1 - mix) softmax(v) + mix softmax(o)`: the network's distribution
    /// mixed with its prior's (log-intensity `o`); each cell is staged as
    /// the pair `(v, o)`.
    Mixture {
        net: LogSumExp,
        prior: LogSumExp,
        mix: f64,
    },
    /// `v / Σ v`.
    Normalise { sum: f64 },
    /// As they are (speed, m/s).
    Copy,
}

impl Finish {
    /// Values staged per cell.
    fn staged(&self) -> usize {
        match self {
            Finish::Mixture { .. } => 2,
            _ => 1,
        }
    }

    /// Adds a cell's value `v` (and its prior's log-intensity `o`, which
    /// only a mixture keeps).
    fn add(&mut self, v: f64, o: f64) {
        match self {
            Finish::Softmax(lse) => lse.add(v),
            Finish::Mixture { net, prior, .. } => {
                net.add(v);
                prior.add(o);
            }
            Finish::Normalise { sum } => *sum += v,
            Finish::Copy => {}
        }
    }

    /// A cell's output from its staged values.
    fn apply(&self) -> impl Fn(&[f64]) -> f32 {
        let this = *self;
        let inv = match this {
            Finish::Normalise { sum } => (1.0 / sum) as f32,
            _ => 1.0,
        };
        move |v| match this {
            Finish::Softmax(lse) => ((v[0] - lse.max).exp() / lse.sum) as f32,
            Finish::Mixture { net, prior, mix } => {
                let q = (v[0] - net.max).exp() / net.sum;
                let p = (v[1] - prior.max).exp() / prior.sum;
                ((1.0 - mix) * q + mix * p) as f32
            }
            Finish::Normalise { .. } => v[0] as f32 * inv,
            Finish::Copy => v[0] as f32,
        }
    }
}

/// The accumulated window outputs of a band of rows `[row0, row0 + rows)`,
/// each cell's targets interleaved.
struct RollingRows {
    targets: usize,
    width: usize,
    row0: usize,
    sum: Vec<f64>,
    weight: Vec<f64>,
}

impl RollingRows {
    fn rows(&self) -> usize {
        self.weight.len() / self.width
    }

    /// Makes room for rows up to `end` (exclusive).
    fn extend_to(&mut self, end: usize) {
        let rows = end.saturating_sub(self.row0).max(self.rows());
        self.weight.resize(rows * self.width, 0.0);
        self.sum.resize(rows * self.width * self.targets, 0.0);
    }

    fn add(&mut self, w: CropWindow, p: &Layers, weights: Option<&[f32]>) {
        let s = w.size;
        for r in 0..s {
            let row = w.row + r - self.row0;
            for k in 0..s.min(self.width.saturating_sub(w.col)) {
                let cell = row * self.width + w.col + k;
                let wt = weights.map_or(1.0, |x| x[r * s + k] as f64);
                self.weight[cell] += wt;
                for t in 0..self.targets {
                    self.sum[cell * self.targets + t] += wt * p.channel(t)[r * s + k] as f64;
                }
            }
        }
    }

    /// Removes the rows before `end`, returning their means `[rows, W,
    /// targets]` (0 where no window reached) and how many cells were covered.
    fn take_until(&mut self, end: usize) -> (Vec<f32>, usize) {
        let n = (end.saturating_sub(self.row0)).min(self.rows()) * self.width;
        let covered = self.weight[..n].iter().filter(|&&c| c > 0.0).count();
        let means = (0..n * self.targets)
            .map(|i| {
                let c = self.weight[i / self.targets];
                if c > 0.0 {
                    (self.sum[i] / c) as f32
                } else {
                    0.0
                }
            })
            .collect();
        self.weight.drain(..n);
        self.sum.drain(..n * self.targets);
        self.row0 += n / self.width;
        (means, covered)
    }
}

impl Predictor {
    /// Predicts the map `rows` (cells of `cell_m` metres) in strips and
    /// writes one `.npy` `[H, W]` per target to `outputs` (in the order of
    /// the model's targets): distributions summing to 1, speed in m/s, as
    /// [`Predictor::predict_scene`] with sliding windows would. Each file is
    /// written whole or not at all. `progress` is told the windows done and
    /// their total.
    pub fn predict_tiled(
        &self,
        rows: &mut dyn SemanticRows,
        cell_m: f64,
        options: &TiledOptions,
        outputs: &[PathBuf],
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<TiledSummary> {
        let (channels, width, height) = rows.shape();
        let targets = self.spec.targets.len();
        if channels != self.spec.in_channels() {
            return Err(PredictError::Setup(format!(
                "the map has {channels} semantic channels, the model was trained on {}",
                self.spec.in_channels()
            )));
        }
        if outputs.len() != targets {
            return Err(PredictError::Setup(format!(
                "{} output files for {targets} targets",
                outputs.len()
            )));
        }
        if let Some(p) = self.priors.iter().find(|p| !p.target().is_distribution()) {
            return Err(PredictError::Setup(format!(
                "this run corrects a {} prior of speed, which is predicted whole-map only: \
                 predict the scene without tiles",
                p.kind()
            )));
        }
        let size = self.crop_size;
        let (pw, ph) = (width.max(size), height.max(size));
        let windows = sliding_windows(pw, ph, size, options.stride)?;
        let strip = options.strip_rows.max(size);
        let priors: Vec<BandedPrior<'_>> = if self.priors.is_empty() {
            Vec::new()
        } else {
            self.priors
                .iter()
                .map(|p| p.banded(rows, cell_m))
                .collect::<std::result::Result<_, _>>()?
        };
        let map = self.map_predictor();
        let weights = self.stitching.taper.then(|| taper_weights(size));
        let views = self.stitching.views();
        let total_jobs = windows.len() * views.len();

        let dir = |p: &Path| match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
            _ => PathBuf::from("."),
        };
        let mut staged: Vec<BufWriter<File>> = outputs
            .iter()
            .map(|p| {
                tempfile::tempfile_in(dir(p))
                    .map(BufWriter::new)
                    .map_err(|e| PredictError::Io(at(p)(e)))
            })
            .collect::<Result<_>>()?;
        let mut finish: Vec<Finish> = self
            .spec
            .targets
            .iter()
            .enumerate()
            .map(|(i, &t)| match (t, self.objective) {
                (Target::Speed, _) => Finish::Copy,
                (_, Objective::Poisson { .. }) if i < priors.len() && self.prior_mix > 0.0 => {
                    Finish::Mixture {
                        net: LogSumExp::default(),
                        prior: LogSumExp::default(),
                        mix: self.prior_mix,
                    }
                }
                (_, Objective::Poisson { .. }) => Finish::Softmax(LogSumExp::default()),
                _ => Finish::Normalise { sum: 0.0 },
            })
            .collect();

        let mut acc = RollingRows {
            targets,
            width: pw,
            row0: 0,
            sum: Vec::new(),
            weight: Vec::new(),
        };
        let (mut covered, mut done, mut written) = (0usize, 0usize, 0usize);
        let mut next = 0;
        while next < windows.len() {
            // A strip: whole rows of windows whose cells fit `strip` rows.
            let first_row = windows[next].row;
            let mut end = next;
            while end < windows.len() && windows[end].row + size <= first_row + strip {
                end += 1;
            }
            while end < windows.len() && windows[end].row == windows[end - 1].row {
                end += 1;
            }
            let last_row = windows[end - 1].row;
            let region = padded_rows(rows, first_row, last_row + size, pw)?;
            acc.extend_to(last_row + size);
            let jobs: Vec<(CropWindow, Symmetry)> = windows[next..end]
                .iter()
                .flat_map(|&w| views.iter().map(move |&v| (w, v)))
                .collect();
            map.window_outputs(&region, first_row, &jobs, options.batch, |w, p| {
                acc.add(w, &p, weights.as_deref());
                done += 1;
                if done % 64 == 0 {
                    progress(done, total_jobs);
                }
                Ok(())
            })?;
            next = end;
            // Rows before the next strip's first window are final.
            let complete = windows.get(next).map_or(ph, |w| w.row);
            let (means, c) = acc.take_until(complete);
            covered += c;
            let (r0, r1) = (written, complete.min(height));
            if r1 > r0 {
                let offsets: Vec<Vec<f32>> = priors
                    .iter()
                    .map(|p| p.log_intensity_rows(rows, r0, r1))
                    .collect::<std::result::Result<_, _>>()?;
                for (t, (out, fin)) in staged.iter_mut().zip(&mut finish).enumerate() {
                    for r in 0..r1 - r0 {
                        for k in 0..width {
                            let raw = means[(r * pw + k) * targets + t] as f64;
                            let o = offsets.get(t).map_or(0.0, |o| o[r * width + k] as f64);
                            let v = match (self.spec.targets[t], offsets.get(t)) {
                                (Target::Speed, _) => raw * SPEED_SCALE_MPS as f64,
                                (_, Some(_)) => self.correction_weight * raw + o,
                                (_, None) => raw,
                            };
                            fin.add(v, o);
                            for x in [v, o].iter().take(fin.staged()) {
                                out.write_all(&x.to_le_bytes())
                                    .map_err(|e| PredictError::Io(at(&outputs[t])(e)))?;
                            }
                        }
                    }
                }
                written = r1;
            }
        }
        progress(total_jobs, total_jobs);

        for ((out, fin), path) in staged.into_iter().zip(&finish).zip(outputs) {
            let mut file = out
                .into_inner()
                .map_err(|e| PredictError::Io(at(path)(e.into_error())))?;
            file.seek(SeekFrom::Start(0))
                .map_err(|e| PredictError::Io(at(path)(e)))?;
            let value = fin.apply();
            crate::io::atomic_write_with(path, |dst| {
                let mut w = npyz::WriteOptions::new()
                    .default_dtype()
                    .shape(&[height as u64, width as u64])
                    .writer(BufWriter::new(dst))
                    .begin_nd()?;
                let mut src = BufReader::new(&mut file);
                let (mut buf, mut cell) = ([0u8; 8], [0.0f64; 2]);
                let staged = fin.staged();
                for _ in 0..width * height {
                    for x in &mut cell[..staged] {
                        src.read_exact(&mut buf)?;
                        *x = f64::from_le_bytes(buf);
                    }
                    w.push(&value(&cell[..staged]))?;
                }
                w.finish()
            })?;
        }
        Ok(TiledSummary {
            width,
            height,
            windows: windows.len(),
            coverage: covered as f64 / (pw * ph) as f64,
        })
    }
}

/// Map rows `r0..r1` padded with empty cells to `width` columns and past
/// the map's last row (as [`crate::crops::pad_to`] pads a small map).
fn padded_rows(rows: &mut dyn SemanticRows, r0: usize, r1: usize, width: usize) -> Result<Layers> {
    let (_, _, h) = rows.shape();
    let band = rows.rows(r0.min(h), r1.min(h))?;
    if band.width() == width && band.height() == r1 - r0 {
        return Ok(band);
    }
    Ok(pad_to_shape(&band, width, r1 - r0))
}
