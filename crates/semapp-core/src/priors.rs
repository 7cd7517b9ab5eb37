//! Ground-truth prior grids (occupancy, stops, speed) from trajectories, the
//! paper's box smoothing, and import of the semapp2 authors' precomputed grids.
//!
//! Definitions (see `docs/design.md` for how they relate to the authors' code):
//! - **occupancy**: the number of distinct tracks that enter each cell. Every
//!   segment between consecutive samples (closer than `max_gap_s` in time) is
//!   traversed exactly, so fast walkers and sparse sampling leave no gaps.
//! - **dwell**: seconds spent in each cell, summed over tracks (a variant of occupancy).
//! - **stops**: the number of distinct tracks whose smoothed speed stays below
//!   `stop_speed_mps` for at least `stop_min_s` in that cell's neighbourhood.
//! - **speed**: time-weighted mean smoothed speed (m/s) of the pedestrians in
//!   the cell; 0 where nobody passed.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::grid::{resample_area_to, Grid};
use crate::tracks::{Track, TrackSet};

#[derive(Debug, thiserror::Error)]
pub enum PriorsError {
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("{path}:{line}: {message}")]
    Syntax {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

type Result<T> = std::result::Result<T, PriorsError>;

/// The cell grid of a scene: `width x height` cells of `cell_m` metres, origin
/// at the map's top-left corner.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridSpec {
    pub width: usize,
    pub height: usize,
    pub cell_m: f64,
}

/// A box filter of `size x size` cells applied `passes` times.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoxSmoothing {
    pub size: usize,
    pub passes: usize,
}

impl BoxSmoothing {
    pub const NONE: Self = Self { size: 1, passes: 0 };

    /// Smooths in place. Border: reflect-101 (OpenCV's default, as the
    /// authors used). An even kernel has no centre cell: OpenCV anchors it
    /// at `size/2`, which shifts the map by half a cell per pass (one cell
    /// over the paper's two passes). We alternate the anchor between passes
    /// instead, so that an even number of passes is centred.
    pub fn apply(&self, grid: &mut Grid) {
        if self.size <= 1 {
            return;
        }
        let (w, h) = (grid.width(), grid.height());
        let mut tmp = vec![0f32; w * h];
        for pass in 0..self.passes {
            let before = if pass % 2 == 0 {
                self.size / 2
            } else {
                self.size - 1 - self.size / 2
            };
            box_1d(grid.data(), &mut tmp, w, h, self.size, before, true);
            box_1d(&tmp, grid.data_mut(), w, h, self.size, before, false);
        }
    }
}

/// Reflect-101 index into `0..n` (`-1 -> 1`, `n -> n - 2`); clamps when `n < 2`.
fn reflect101(i: isize, n: usize) -> usize {
    if n < 2 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let mut i = i.rem_euclid(period);
    if i >= n as isize {
        i = period - i;
    }
    i as usize
}

/// Mean over a window of `size` cells starting `before` cells ahead, along
/// rows (`horizontal`) or columns.
fn box_1d(
    src: &[f32],
    dst: &mut [f32],
    w: usize,
    h: usize,
    size: usize,
    before: usize,
    horizontal: bool,
) {
    let inv = 1.0 / size as f32;
    let (n, lines) = if horizontal { (w, h) } else { (h, w) };
    let at = |line: usize, k: usize| {
        if horizontal {
            line * w + k
        } else {
            k * w + line
        }
    };
    for line in 0..lines {
        for k in 0..n {
            let mut s = 0f32;
            for d in 0..size {
                let idx = reflect101(k as isize - before as isize + d as isize, n);
                s += src[at(line, idx)];
            }
            dst[at(line, k)] = s * inv;
        }
    }
}

/// The paper's smoothing of each ground-truth grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PriorSmoothing {
    pub occupancy: BoxSmoothing,
    pub stops: BoxSmoothing,
    pub speed: BoxSmoothing,
}

impl Default for PriorSmoothing {
    /// 4x4 box twice for occupancy and speed, 8x8 twice for stops (the paper's).
    fn default() -> Self {
        let b4 = BoxSmoothing { size: 4, passes: 2 };
        Self {
            occupancy: b4,
            stops: BoxSmoothing { size: 8, passes: 2 },
            speed: b4,
        }
    }
}

impl PriorSmoothing {
    pub const NONE: Self = Self {
        occupancy: BoxSmoothing::NONE,
        stops: BoxSmoothing::NONE,
        speed: BoxSmoothing::NONE,
    };
}

/// Parameters of the ground-truth construction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PriorOptions {
    /// Consecutive samples further apart in time are not joined (a track
    /// that left the view and came back elsewhere).
    pub max_gap_s: f64,
    /// Raw speed is the displacement over this backward window, which
    /// averages out per-frame annotation jitter (the paper's 0.5 s step).
    pub speed_window_s: f64,
    /// Time constant of the exponential smoothing of speed.
    pub speed_tau_s: f64,
    /// A pedestrian slower than this is standing still.
    pub stop_speed_mps: f64,
    /// ... for at least this long, to count as a stop.
    pub stop_min_s: f64,
    pub smoothing: PriorSmoothing,
}

impl Default for PriorOptions {
    fn default() -> Self {
        Self {
            max_gap_s: 1.0,
            speed_window_s: 0.5,
            speed_tau_s: 0.5,
            stop_speed_mps: 0.2,
            stop_min_s: 2.0,
            smoothing: PriorSmoothing::default(),
        }
    }
}

/// The ground-truth grids of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Priors {
    /// Distinct tracks per cell, smoothed, normalised to sum 1 (all zero without tracks).
    pub occupancy: Grid,
    /// Seconds per cell, smoothed, normalised to sum 1.
    pub dwell: Grid,
    /// Distinct stopping tracks per cell, smoothed, normalised to sum 1.
    pub stops: Grid,
    /// Mean smoothed speed in m/s (0 where nobody passed).
    pub speed: Grid,
    /// Tracks that left at least one sample on the grid.
    pub track_count: usize,
}

/// Calls `visit(col, row, fraction)` for every cell the segment `a -> b`
/// (in cell units) passes through, with the fraction of the segment inside
/// that cell (exact grid traversal, Amanatides & Woo 1987). Cells outside
/// the grid are skipped.
pub fn traverse_segment(
    a: (f64, f64),
    b: (f64, f64),
    width: usize,
    height: usize,
    mut visit: impl FnMut(usize, usize, f64),
) {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let mut cx = a.0.floor() as i64;
    let mut cy = a.1.floor() as i64;
    let ex = b.0.floor() as i64;
    let ey = b.1.floor() as i64;
    let step_x: i64 = if dx > 0.0 { 1 } else { -1 };
    let step_y: i64 = if dy > 0.0 { 1 } else { -1 };
    let t_delta_x = if dx != 0.0 {
        (1.0 / dx).abs()
    } else {
        f64::INFINITY
    };
    let t_delta_y = if dy != 0.0 {
        (1.0 / dy).abs()
    } else {
        f64::INFINITY
    };
    let mut t_max_x = if dx > 0.0 {
        (cx as f64 + 1.0 - a.0) / dx
    } else if dx < 0.0 {
        (cx as f64 - a.0) / dx
    } else {
        f64::INFINITY
    };
    let mut t_max_y = if dy > 0.0 {
        (cy as f64 + 1.0 - a.1) / dy
    } else if dy < 0.0 {
        (cy as f64 - a.1) / dy
    } else {
        f64::INFINITY
    };
    let inside = |x: i64, y: i64| x >= 0 && y >= 0 && (x as usize) < width && (y as usize) < height;
    let mut t = 0.0f64;
    // Bounded walk: a segment crosses at most |ex-cx| + |ey-cy| cell borders.
    let max_steps = (ex - cx).unsigned_abs() + (ey - cy).unsigned_abs();
    for _ in 0..=max_steps {
        let t_next = t_max_x.min(t_max_y).min(1.0);
        if inside(cx, cy) {
            visit(cx as usize, cy as usize, (t_next - t).max(0.0));
        }
        if (cx == ex && cy == ey) || t_next >= 1.0 {
            break;
        }
        t = t_next;
        if t_max_x < t_max_y {
            cx += step_x;
            t_max_x += t_delta_x;
        } else {
            cy += step_y;
            t_max_y += t_delta_y;
        }
    }
}

/// Smoothed speed (m/s) at every sample of a track: displacement over a
/// backward window, then an exponential filter with time constant `tau`.
pub fn smoothed_speeds(track: &Track, window_s: f64, tau_s: f64) -> Vec<f64> {
    let s = &track.samples;
    let mut out = Vec::with_capacity(s.len());
    let mut j = 0usize;
    let mut ema: Option<f64> = None;
    for i in 0..s.len() {
        while j + 1 < i && s[i].t - s[j + 1].t >= window_s {
            j += 1;
        }
        let dt = s[i].t - s[j].t;
        let raw = if i > 0 && dt > 0.0 {
            ((s[i].x - s[j].x).hypot(s[i].y - s[j].y)) / dt
        } else {
            0.0
        };
        let v = match ema {
            None => raw,
            Some(prev) => {
                let step = if i > 0 { s[i].t - s[i - 1].t } else { 0.0 };
                let alpha = if tau_s > 0.0 {
                    1.0 - (-step / tau_s).exp()
                } else {
                    1.0
                };
                prev + alpha * (raw - prev)
            }
        };
        // The first sample has no displacement yet: let the second define it.
        ema = if i == 0 { None } else { Some(v) };
        out.push(v);
    }
    if out.len() > 1 {
        out[0] = out[1];
    }
    out
}

/// Builds the ground-truth grids of `tracks` on `spec`.
pub fn build_priors(tracks: &TrackSet, spec: &GridSpec, opts: &PriorOptions) -> Priors {
    let mut builder = PriorsBuilder::new(spec, opts);
    for track in &tracks.tracks {
        builder.add(track);
    }
    builder.finish()
}

/// Accumulates ground truth one track at a time, so a long trajectory file
/// can be streamed through it ([`crate::tracks::stream_tracks`]): memory is
/// the grids and one track, whatever the number of tracks. Tracks may come
/// in any order; the grids do not depend on it.
pub struct PriorsBuilder {
    spec: GridSpec,
    opts: PriorOptions,
    occupancy: Vec<f32>,
    stops: Vec<f32>,
    dwell: Vec<f64>,
    speed_time: Vec<f64>,
    track_count: usize,
    /// The current track's visited cells (and those where it stopped), to
    /// count each track once per cell.
    visited: Vec<usize>,
    stopped_at: Vec<usize>,
}

impl PriorsBuilder {
    pub fn new(spec: &GridSpec, opts: &PriorOptions) -> Self {
        let n = spec.width * spec.height;
        Self {
            spec: *spec,
            opts: *opts,
            occupancy: vec![0.0; n],
            stops: vec![0.0; n],
            dwell: vec![0.0; n],
            speed_time: vec![0.0; n],
            track_count: 0,
            visited: Vec::new(),
            stopped_at: Vec::new(),
        }
    }

    /// Adds one track (its samples sorted by time).
    pub fn add(&mut self, track: &Track) {
        let (w, h) = (self.spec.width, self.spec.height);
        let cell_m = self.spec.cell_m;
        let opts = &self.opts;
        let to_cell = |x: f64, y: f64| (x / cell_m, y / cell_m);
        let speeds = smoothed_speeds(track, opts.speed_window_s, opts.speed_tau_s);
        let stopped = stopped_samples(track, &speeds, opts);
        let s = &track.samples;
        self.visited.clear();
        self.stopped_at.clear();
        let (visited, stopped_at) = (&mut self.visited, &mut self.stopped_at);
        let (dwell, speed_time) = (&mut self.dwell, &mut self.speed_time);
        for i in 0..s.len() {
            let p = to_cell(s[i].x, s[i].y);
            let joined = i + 1 < s.len() && s[i + 1].t - s[i].t <= opts.max_gap_s;
            if joined {
                let q = to_cell(s[i + 1].x, s[i + 1].y);
                let dt = s[i + 1].t - s[i].t;
                let v = 0.5 * (speeds[i] + speeds[i + 1]);
                let stop = stopped[i] && stopped[i + 1];
                traverse_segment(p, q, w, h, |c, r, frac| {
                    let k = r * w + c;
                    // Consecutive visits are mostly the same cell: keep the
                    // list (sorted below) short.
                    if visited.last() != Some(&k) {
                        visited.push(k);
                    }
                    if stop && stopped_at.last() != Some(&k) {
                        stopped_at.push(k);
                    }
                    dwell[k] += frac * dt;
                    speed_time[k] += frac * dt * v;
                });
            } else {
                // An isolated sample still shows where the person was.
                let (c, r) = (p.0.floor(), p.1.floor());
                if c >= 0.0 && r >= 0.0 && (c as usize) < w && (r as usize) < h {
                    let k = r as usize * w + c as usize;
                    if visited.last() != Some(&k) {
                        visited.push(k);
                    }
                    if stopped[i] && stopped_at.last() != Some(&k) {
                        stopped_at.push(k);
                    }
                }
            }
        }
        self.track_count += !visited.is_empty() as usize;
        for (cells, grid) in [
            (visited, &mut self.occupancy),
            (stopped_at, &mut self.stops),
        ] {
            cells.sort_unstable();
            cells.dedup();
            for &k in cells.iter() {
                grid[k] += 1.0;
            }
        }
    }

    /// Smooths and normalises the grids.
    pub fn finish(self) -> Priors {
        let (w, h) = (self.spec.width, self.spec.height);
        let sm = &self.opts.smoothing;
        let to_f32 = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect::<Vec<f32>>();
        let grid = |v: Vec<f32>| Grid::from_vec(w, h, v).unwrap_or_else(|| Grid::zeros(w, h));
        let mut occ = grid(self.occupancy);
        sm.occupancy.apply(&mut occ);
        occ.normalize_sum();
        let mut stop_grid = grid(self.stops);
        sm.stops.apply(&mut stop_grid);
        stop_grid.normalize_sum();
        let mut dwell_grid = grid(to_f32(self.dwell));
        let speed_num = grid(to_f32(self.speed_time));
        let speed = weighted_mean(speed_num, dwell_grid.clone(), sm.speed);
        sm.occupancy.apply(&mut dwell_grid);
        dwell_grid.normalize_sum();
        Priors {
            occupancy: occ,
            dwell: dwell_grid,
            stops: stop_grid,
            speed,
            track_count: self.track_count,
        }
    }
}

/// `smooth(numerator) / smooth(weight)` where the weight is positive, else 0:
/// smoothing a mean directly would blend it with the zeros of empty cells.
fn weighted_mean(mut num: Grid, mut weight: Grid, smoothing: BoxSmoothing) -> Grid {
    let support: Vec<bool> = weight.data().iter().map(|&v| v > 0.0).collect();
    smoothing.apply(&mut num);
    smoothing.apply(&mut weight);
    let data = num
        .data()
        .iter()
        .zip(weight.data())
        .zip(&support)
        .map(|((&n, &d), &s)| if s && d > 0.0 { n / d } else { 0.0 })
        .collect();
    Grid::from_vec(num.width(), num.height(), data).unwrap_or_else(|| Grid::zeros(0, 0))
}

/// Marks samples inside a run of smoothed speed below the stop threshold
/// that lasts at least `stop_min_s`.
fn stopped_samples(track: &Track, speeds: &[f64], opts: &PriorOptions) -> Vec<bool> {
    let s = &track.samples;
    let mut out = vec![false; s.len()];
    let mut i = 0;
    while i < s.len() {
        if speeds[i] >= opts.stop_speed_mps {
            i += 1;
            continue;
        }
        let start = i;
        while i + 1 < s.len()
            && speeds[i + 1] < opts.stop_speed_mps
            && s[i + 1].t - s[i].t <= opts.max_gap_s
        {
            i += 1;
        }
        if s[i].t - s[start].t >= opts.stop_min_s {
            out[start..=i].iter_mut().for_each(|v| *v = true);
        }
        i += 1;
    }
    out
}

/// Reads one of the authors' `humandensity-*.csv` grids: comma-separated
/// numbers, one row of cells per line.
pub fn read_density_csv(path: &Path) -> Result<Grid> {
    let text = crate::io::read_to_string(path)?;
    let mut data = Vec::new();
    let mut width = None;
    let mut height = 0usize;
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let before = data.len();
        for (k, field) in line.split(',').enumerate() {
            let f = field.trim();
            let v: f32 = f.parse().map_err(|_| PriorsError::Syntax {
                path: path.to_owned(),
                line: i + 1,
                message: format!("column {}: \"{f}\" is not a number", k + 1),
            })?;
            if !v.is_finite() || v < 0.0 {
                return Err(PriorsError::Syntax {
                    path: path.to_owned(),
                    line: i + 1,
                    message: format!("column {}: {v} is not a finite non-negative value", k + 1),
                });
            }
            data.push(v);
        }
        let n = data.len() - before;
        match width {
            None => width = Some(n),
            Some(w) if w != n => {
                return Err(PriorsError::Syntax {
                    path: path.to_owned(),
                    line: i + 1,
                    message: format!("{n} columns where earlier rows have {w}"),
                })
            }
            _ => {}
        }
        height += 1;
    }
    let width = width.ok_or_else(|| PriorsError::Invalid {
        path: path.to_owned(),
        message: "empty grid".into(),
    })?;
    Grid::from_vec(width, height, data).ok_or_else(|| PriorsError::Invalid {
        path: path.to_owned(),
        message: "ragged grid".into(),
    })
}

/// Grid cells per second of one unit of the authors' `-vel.csv` values.
///
/// Their notebook (the version whose grid sizes match the published CSVs)
/// smooths the per-frame displacement in grid cells, divides it by a
/// hard-coded `dt = 1.2` and saves it times 255; SDD rows are 30 fps apart.
/// So one unit is 30 × 1.2 / 255 cells per second. With it the median speed
/// of gates2, coupa3 and hyang3 comes out at 1.36, 1.15 and 1.44 m/s, while
/// the raw gates/video2 annotations give 1.37 m/s for moving pedestrians;
/// reading the values as "cells per 0.5 s" would give an impossible 19 m/s.
pub const AUTHORS_SPEED_UNIT: f64 = 30.0 * 1.2 / 255.0;

/// The authors' three grids of one map, at their own cell size.
#[derive(Debug, Clone)]
pub struct AuthorsGrids {
    pub occupancy: Grid,
    pub stops: Grid,
    /// The authors' speed values, in [`AUTHORS_SPEED_UNIT`] × grid cells per second.
    pub speed: Grid,
    pub cell_m: f64,
}

impl AuthorsGrids {
    /// Reads `humandensity-<map>-{new,stop,vel}.csv` from `dir`.
    pub fn read(dir: &Path, map: &str, cell_m: f64) -> Result<Self> {
        let file = |kind: &str| dir.join(format!("humandensity-{map}-{kind}.csv"));
        let occupancy = read_density_csv(&file("new"))?;
        let stops = read_density_csv(&file("stop"))?;
        let speed = read_density_csv(&file("vel"))?;
        for (g, kind) in [(&stops, "stop"), (&speed, "vel")] {
            if (g.width(), g.height()) != (occupancy.width(), occupancy.height()) {
                return Err(PriorsError::Invalid {
                    path: file(kind),
                    message: format!(
                        "{}x{} cells, but the occupancy grid is {}x{}",
                        g.width(),
                        g.height(),
                        occupancy.width(),
                        occupancy.height()
                    ),
                });
            }
        }
        Ok(Self {
            occupancy,
            stops,
            speed,
            cell_m,
        })
    }

    /// Resamples (area-weighted) onto `spec`, converts speed to m/s,
    /// smooths as configured and normalises occupancy and stops to sum 1.
    pub fn to_priors(&self, spec: &GridSpec, smoothing: &PriorSmoothing) -> Priors {
        let ratio = spec.cell_m / self.cell_m;
        let (sw, sh) = (self.occupancy.width(), self.occupancy.height());
        let resample =
            |g: &Grid| resample_area_to(g.data(), sw, sh, ratio, spec.width, spec.height);
        let mut occupancy = resample(&self.occupancy);
        smoothing.occupancy.apply(&mut occupancy);
        occupancy.normalize_sum();
        let mut stops = resample(&self.stops);
        smoothing.stops.apply(&mut stops);
        stops.normalize_sum();
        let to_mps = (AUTHORS_SPEED_UNIT * self.cell_m) as f32;
        let mps: Vec<f32> = self.speed.data().iter().map(|&v| v * to_mps).collect();
        let present: Vec<f32> = mps.iter().map(|&v| (v > 0.0) as u8 as f32).collect();
        let speed = weighted_mean(
            resample_area_to(&mps, sw, sh, ratio, spec.width, spec.height),
            resample_area_to(&present, sw, sh, ratio, spec.width, spec.height),
            smoothing.speed,
        );
        Priors {
            dwell: occupancy.clone(),
            occupancy,
            stops,
            speed,
            track_count: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tracks::Sample;

    fn track(id: u64, pts: &[(f64, f64, f64)]) -> Track {
        Track {
            id,
            label: "Pedestrian".into(),
            samples: pts.iter().map(|&(t, x, y)| Sample { t, x, y }).collect(),
        }
    }

    #[test]
    fn traversal_visits_every_crossed_cell_with_fractions_summing_to_one() {
        let mut cells = Vec::new();
        traverse_segment((0.5, 0.5), (3.5, 0.5), 10, 10, |c, r, f| {
            cells.push((c, r, f))
        });
        assert_eq!(
            cells.iter().map(|&(c, r, _)| (c, r)).collect::<Vec<_>>(),
            [(0, 0), (1, 0), (2, 0), (3, 0)]
        );
        let fr: Vec<f64> = cells.iter().map(|c| c.2).collect();
        assert!((fr[0] - 1.0 / 6.0).abs() < 1e-12 && (fr[1] - 1.0 / 3.0).abs() < 1e-12);
        let mut total = 0.0;
        let mut n = 0;
        traverse_segment((0.2, 0.3), (4.9, 2.7), 10, 10, |_, _, f| {
            total += f;
            n += 1;
        });
        assert!((total - 1.0).abs() < 1e-12);
        assert_eq!(n, 4 + 2 + 1); // |dx| + |dy| + 1 cells for a generic line
    }

    #[test]
    fn occupancy_counts_distinct_tracks_and_fills_gaps() {
        let spec = GridSpec {
            width: 5,
            height: 2,
            cell_m: 1.0,
        };
        // Track 0 runs along row 0 in two big jumps (1 sample per 2 cells) and back.
        let ts = TrackSet {
            tracks: vec![
                track(0, &[(0.0, 0.5, 0.5), (0.5, 4.5, 0.5), (1.0, 0.5, 0.5)]),
                track(1, &[(0.0, 2.5, 0.5), (0.5, 2.5, 1.5)]),
            ],
        };
        let opts = PriorOptions {
            smoothing: PriorSmoothing::NONE,
            ..Default::default()
        };
        let p = build_priors(&ts, &spec, &opts);
        // Counts 1,1,2,1,1 / 0,0,1,0,0 over 7 visits -> normalised.
        let expect = [1., 1., 2., 1., 1., 0., 0., 1., 0., 0.].map(|v: f32| v / 7.0);
        for (a, b) in p.occupancy.data().iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{:?}", p.occupancy.data());
        }
        assert_eq!(p.track_count, 2);
        // Speed: track 0 moves 4 m per 0.5 s = 8 m/s everywhere it goes.
        assert!(
            (p.speed.get(0, 0) - 8.0).abs() < 1e-4,
            "{}",
            p.speed.get(0, 0)
        );
        assert!((p.dwell.sum() - 1.0).abs() < 1e-5);
    }

    /// The grids do not depend on the order tracks are added in (a streamed
    /// file hands them over in file order, a whole read sorted by id).
    #[test]
    fn ground_truth_does_not_depend_on_track_order() {
        let spec = GridSpec {
            width: 6,
            height: 4,
            cell_m: 1.0,
        };
        let tracks: Vec<Track> = (0..5)
            .map(|i| {
                let y = 0.5 + 0.7 * i as f64;
                let pts: Vec<(f64, f64, f64)> = (0..12)
                    .map(|k| (k as f64 * 0.5, 0.2 + 0.45 * k as f64 * (i % 3) as f64, y))
                    .collect();
                track(i, &pts)
            })
            .collect();
        let opts = PriorOptions::default();
        let forward = build_priors(
            &TrackSet {
                tracks: tracks.clone(),
            },
            &spec,
            &opts,
        );
        let mut reversed = tracks;
        reversed.reverse();
        let backward = build_priors(&TrackSet { tracks: reversed }, &spec, &opts);
        assert_eq!(forward.track_count, 5);
        assert!(forward.stops.sum() > 0.0, "track 0 stands still");
        for (a, b) in [
            (&forward.occupancy, &backward.occupancy),
            (&forward.stops, &backward.stops),
            (&forward.dwell, &backward.dwell),
            (&forward.speed, &backward.speed),
        ] {
            for (x, y) in a.data().iter().zip(b.data()) {
                assert!((x - y).abs() <= 1e-6 * x.abs().max(1e-6), "{x} {y}");
            }
        }
    }

    #[test]
    fn stops_need_slow_speed_for_long_enough() {
        let spec = GridSpec {
            width: 4,
            height: 1,
            cell_m: 1.0,
        };
        // Walks to cell 2 at 1 m/s and stands 4 s; a second track stands only 1 s.
        let mut pts = vec![];
        let mut t = 0.0;
        for k in 0..=20 {
            pts.push((t, 0.5 + k as f64 * 0.1, 0.5));
            t += 0.1;
        }
        for _ in 0..40 {
            pts.push((t, 2.5, 0.5));
            t += 0.1;
        }
        let long = track(0, &pts);
        let short = track(1, &pts[..31]);
        let opts = PriorOptions {
            smoothing: PriorSmoothing::NONE,
            ..Default::default()
        };
        let p = build_priors(&TrackSet { tracks: vec![long] }, &spec, &opts);
        assert!(p.stops.get(2, 0) > 0.99, "{:?}", p.stops.data());
        let p = build_priors(
            &TrackSet {
                tracks: vec![short],
            },
            &spec,
            &opts,
        );
        assert_eq!(p.stops.sum(), 0.0);
    }

    #[test]
    fn smoothed_speed_of_uniform_walk_is_its_speed() {
        let pts: Vec<_> = (0..60)
            .map(|k| (k as f64 / 30.0, k as f64 * 0.045, 0.0))
            .collect();
        let v = smoothed_speeds(&track(0, &pts), 0.5, 0.5);
        assert!(v.iter().all(|&s| (s - 1.35).abs() < 1e-9), "{v:?}");
    }

    #[test]
    fn box_smoothing_preserves_mass_and_is_centred_over_two_passes() {
        let mut g = Grid::zeros(11, 11);
        g.set(5, 5, 1.0);
        BoxSmoothing { size: 4, passes: 2 }.apply(&mut g);
        assert!((g.sum() - 1.0).abs() < 1e-6);
        // Symmetric around the impulse: two even passes with alternating anchors.
        for d in 1..4 {
            assert!((g.get(5 - d, 5) - g.get(5 + d, 5)).abs() < 1e-7);
            assert!((g.get(5, 5 - d) - g.get(5, 5 + d)).abs() < 1e-7);
        }
        // 1-D kernel of two 4-boxes is the triangle 1,2,3,4,3,2,1 / 16.
        assert!((g.get(5, 5) - (4.0f32 / 16.0).powi(2)).abs() < 1e-7);
        // Reflect-101 at the border keeps a constant grid constant.
        let mut c = Grid::filled(5, 3, 2.0);
        BoxSmoothing { size: 8, passes: 2 }.apply(&mut c);
        assert!(c.data().iter().all(|&v| (v - 2.0).abs() < 1e-6));
    }

    #[test]
    fn reflect101_matches_opencv() {
        let idx: Vec<usize> = (-3..8).map(|i| reflect101(i, 5)).collect();
        assert_eq!(idx, [3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1]);
    }
}
