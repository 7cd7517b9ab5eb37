//! The native dataset format: one directory per scene.
//!
//! ```text
//! <dataset>/<scene>/scene.toml       name, cell size, grid size, class set, provenance
//! <dataset>/<scene>/semantics.npy    f32 [C, H, W], class fractions per cell
//! <dataset>/<scene>/occupancy.npy    f32 [H, W], sums to 1      (when known)
//! <dataset>/<scene>/dwell.npy        f32 [H, W], sums to 1      (when built from tracks)
//! <dataset>/<scene>/stops.npy        f32 [H, W], sums to 1      (when known)
//! <dataset>/<scene>/speed.npy        f32 [H, W], m/s            (when known)
//! <dataset>/<scene>/reference.png    video frame resampled to the grid's extent (optional)
//! ```
//!
//! Arrays are NumPy `.npy` (little-endian f32, C order) so users can open
//! them with `numpy.load`. Every write goes to a staging directory first and
//! is renamed into place only when complete: a failure leaves no half scene.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use npyz::WriterBuilder;
use serde::{Deserialize, Serialize};

use crate::grid::{Grid, Layers};
use crate::io::at as io;
use crate::semantics::ClassSet;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("{path}: invalid scene.toml: {message}")]
    Meta { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Array { path: PathBuf, message: String },
    #[error("{path}: cannot write image: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{path}: no scenes (no sub-directory with a scene.toml)")]
    Empty { path: PathBuf },
    #[error("{path}: not a dataset directory")]
    NotADataset { path: PathBuf },
    #[error("scene name \"{0}\" must be non-empty and use only letters, digits, '-', '_' and '.'")]
    BadName(String),
    #[error("scene \"{name}\": {message}")]
    Inconsistent { name: String, message: String },
    #[error("scene \"{0}\" given twice")]
    Duplicate(String),
    #[error(
        "{path}: already holds scene(s) {}; nothing was written (replace them with --overwrite)",
        names.join(", ")
    )]
    Exists { path: PathBuf, names: Vec<String> },
}

type Result<T> = std::result::Result<T, DatasetError>;

/// Where a scene came from, for reports and reproducibility.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// e.g. "semapp2-maps", "sdd-annotations", "semapp-sim", "example".
    pub source: String,
    /// Input files, as given on the command line.
    #[serde(default)]
    pub files: Vec<String>,
    /// Metres per pixel of the source map image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metres_per_pixel: Option<f64>,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub notes: String,
}

/// The contents of `scene.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneMeta {
    pub name: String,
    pub cell_m: f64,
    pub width: usize,
    pub height: usize,
    /// Tracks the ground truth was built from (absent for imported grids).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track_count: Option<usize>,
    pub class_set: ClassSet,
    pub provenance: Provenance,
}

impl SceneMeta {
    /// Reads a scene directory's `scene.toml` alone.
    pub fn read(dir: &Path) -> Result<Self> {
        let meta_path = dir.join("scene.toml");
        let text = crate::io::read_to_string(&meta_path)?;
        toml::from_str(&text).map_err(|e| DatasetError::Meta {
            path: meta_path,
            message: e.to_string(),
        })
    }
}

/// One scene in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub meta: SceneMeta,
    pub semantics: Layers,
    pub occupancy: Option<Grid>,
    pub dwell: Option<Grid>,
    pub stops: Option<Grid>,
    pub speed: Option<Grid>,
    pub reference: Option<image::RgbImage>,
}

const GRIDS: [&str; 4] = ["occupancy", "dwell", "stops", "speed"];

/// A ground-truth grid a model can learn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    Occupancy,
    Dwell,
    Stops,
    Speed,
}

impl Target {
    pub const ALL: [Target; 4] = [
        Target::Occupancy,
        Target::Dwell,
        Target::Stops,
        Target::Speed,
    ];

    pub fn name(self) -> &'static str {
        GRIDS[self as usize]
    }

    /// Occupancy, dwell and stops are distributions over the map; speed is not.
    pub fn is_distribution(self) -> bool {
        self != Target::Speed
    }
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Target {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Target::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown target \"{s}\": use occupancy, dwell, stops or speed"))
    }
}

fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

impl Scene {
    /// The ground-truth grids by file stem, present or not.
    pub fn grids(&self) -> [(&'static str, Option<&Grid>); 4] {
        named_grids([&self.occupancy, &self.dwell, &self.stops, &self.speed])
    }

    /// The ground-truth grid of `target`, when known.
    pub fn target(&self, target: Target) -> Option<&Grid> {
        self.grids()[target as usize].1
    }

    pub fn has_ground_truth(&self) -> bool {
        self.occupancy.is_some()
    }

    /// Checks that every array matches the declared size and class set.
    pub fn validate(&self) -> Result<()> {
        let m = &self.meta;
        let bad = |message: String| DatasetError::Inconsistent {
            name: m.name.clone(),
            message,
        };
        if !valid_name(&m.name) {
            return Err(DatasetError::BadName(m.name.clone()));
        }
        if !(m.cell_m > 0.0 && m.cell_m.is_finite()) {
            return Err(bad(format!("cell size {} m is not positive", m.cell_m)));
        }
        let s = &self.semantics;
        if (s.channels(), s.width(), s.height()) != (m.class_set.len(), m.width, m.height) {
            return Err(bad(format!(
                "semantics are [{}, {}, {}] but the scene declares [{}, {}, {}]",
                s.channels(),
                s.height(),
                s.width(),
                m.class_set.len(),
                m.height,
                m.width
            )));
        }
        check_grids(m, self.grids())
    }

    /// Writes the scene into `dir` (which must not exist yet).
    fn write_into(&self, dir: &Path) -> Result<()> {
        self.validate()?;
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let s = &self.semantics;
        write_npy(
            &dir.join("semantics.npy"),
            &[s.channels() as u64, s.height() as u64, s.width() as u64],
            s.data(),
        )?;
        write_scene_files(dir, &self.meta, self.grids(), self.reference.as_ref())
    }

    /// Reads a scene directory.
    pub fn read(dir: &Path) -> Result<Self> {
        let meta = SceneMeta::read(dir)?;
        let sem_path = dir.join("semantics.npy");
        let (shape, data) = read_npy(&sem_path)?;
        let [c, h, w] = shape[..] else {
            return Err(DatasetError::Array {
                path: sem_path,
                message: format!("expected shape [C, H, W], got {shape:?}"),
            });
        };
        let semantics = Layers::from_vec(c, w, h, data).ok_or_else(|| DatasetError::Array {
            path: sem_path.clone(),
            message: "data length does not match its shape".into(),
        })?;
        let mut grids: [Option<Grid>; 4] = Default::default();
        for (slot, name) in grids.iter_mut().zip(GRIDS) {
            *slot = read_grid(dir, name)?;
        }
        let ref_path = dir.join("reference.png");
        let reference = if ref_path.exists() {
            Some(
                image::open(&ref_path)
                    .map_err(|source| DatasetError::Image {
                        path: ref_path.clone(),
                        source,
                    })?
                    .into_rgb8(),
            )
        } else {
            None
        };
        let [occupancy, dwell, stops, speed] = grids;
        let scene = Scene {
            meta,
            semantics,
            occupancy,
            dwell,
            stops,
            speed,
            reference,
        };
        scene.validate()?;
        Ok(scene)
    }
}

fn named_grids(grids: [&Option<Grid>; 4]) -> [(&'static str, Option<&Grid>); 4] {
    let [a, b, c, d] = grids;
    [
        (GRIDS[0], a.as_ref()),
        (GRIDS[1], b.as_ref()),
        (GRIDS[2], c.as_ref()),
        (GRIDS[3], d.as_ref()),
    ]
}

/// Every ground-truth grid has the scene's declared size.
fn check_grids(m: &SceneMeta, grids: [(&str, Option<&Grid>); 4]) -> Result<()> {
    for (name, g) in grids {
        if let Some(g) = g {
            if (g.width(), g.height()) != (m.width, m.height) {
                return Err(DatasetError::Inconsistent {
                    name: m.name.clone(),
                    message: format!(
                        "{name} is {}x{} but the scene is {}x{}",
                        g.width(),
                        g.height(),
                        m.width,
                        m.height
                    ),
                });
            }
        }
    }
    Ok(())
}

/// A scene directory's files but its semantics: `scene.toml`, the
/// ground-truth grids and the reference picture.
fn write_scene_files(
    dir: &Path,
    meta: &SceneMeta,
    grids: [(&str, Option<&Grid>); 4],
    reference: Option<&image::RgbImage>,
) -> Result<()> {
    let meta_path = dir.join("scene.toml");
    let text = toml::to_string_pretty(meta).map_err(|e| DatasetError::Meta {
        path: meta_path.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&meta_path, text).map_err(io(&meta_path))?;
    for (name, g) in grids {
        if let Some(g) = g {
            write_npy(
                &dir.join(format!("{name}.npy")),
                &[g.height() as u64, g.width() as u64],
                g.data(),
            )?;
        }
    }
    if let Some(img) = reference {
        let p = dir.join("reference.png");
        img.save(&p)
            .map_err(|source| DatasetError::Image { path: p, source })?;
    }
    Ok(())
}

/// A scene directory's `<name>.npy` grid (`[H, W]`), or `None` if it has none.
pub fn read_grid(dir: &Path, name: &str) -> Result<Option<Grid>> {
    let p = dir.join(format!("{name}.npy"));
    if !p.exists() {
        return Ok(None);
    }
    let (shape, data) = read_npy(&p)?;
    let [h, w] = shape[..] else {
        return Err(DatasetError::Array {
            path: p,
            message: format!("expected shape [H, W], got {shape:?}"),
        });
    };
    Grid::from_vec(w, h, data)
        .map(Some)
        .ok_or_else(|| DatasetError::Array {
            path: p,
            message: "data length does not match its shape".into(),
        })
}

/// Writes a little-endian f32 C-order `.npy` atomically (temporary file in
/// the same directory, renamed into place when complete).
pub fn write_npy(path: &Path, shape: &[u64], data: &[f32]) -> Result<()> {
    crate::io::atomic_write_with(path, |file| {
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(shape)
            .writer(BufWriter::new(file))
            .begin_nd()?;
        w.extend(data.iter().copied())?;
        w.finish()
    })?;
    Ok(())
}

/// A scene's semantics read a band of rows at a time, so that a map larger
/// than memory can be predicted in strips.
pub trait SemanticRows {
    /// `(channels, width, height)` of the whole map.
    fn shape(&self) -> (usize, usize, usize);
    /// Rows `r0..r1` (`r1 <= height`) of every channel, `[C, r1 - r0, W]`.
    fn rows(&mut self, r0: usize, r1: usize) -> Result<Layers>;
}

impl SemanticRows for &Layers {
    fn shape(&self) -> (usize, usize, usize) {
        (self.channels(), self.width(), self.height())
    }

    fn rows(&mut self, r0: usize, r1: usize) -> Result<Layers> {
        Ok(self.window(0, r0, self.width(), r1 - r0))
    }
}

/// The rows of a `semantics.npy` on disk (little-endian f32, C order,
/// `[C, H, W]`), read on demand: memory is one band, not the map.
pub struct NpyRows {
    path: PathBuf,
    file: File,
    data_offset: u64,
    shape: (usize, usize, usize),
}

impl NpyRows {
    pub fn open(path: &Path) -> Result<Self> {
        let bad = |message: String| DatasetError::Array {
            path: path.to_owned(),
            message,
        };
        let mut file = File::open(path).map_err(io(path))?;
        let header =
            npyz::NpyHeader::from_reader(&mut BufReader::new(&mut file)).map_err(io(path))?;
        if header.order() != npyz::Order::C {
            return Err(bad("Fortran-order arrays are not supported".into()));
        }
        let descr = header.dtype().descr();
        if descr.trim_matches('\'') != "<f4" {
            return Err(bad(format!(
                "reading in bands needs little-endian float32, not {descr}"
            )));
        }
        let [c, h, w] = header.shape()[..] else {
            return Err(bad(format!(
                "expected shape [C, H, W], got {:?}",
                header.shape()
            )));
        };
        let (c, h, w) = (c as usize, h as usize, w as usize);
        // The header's length is in the preamble: 6 magic bytes, the
        // version, then a u16 (version 1) or u32 (later) length.
        let mut pre = [0u8; 12];
        std::io::Seek::seek(&mut file, std::io::SeekFrom::Start(0)).map_err(io(path))?;
        std::io::Read::read_exact(&mut file, &mut pre).map_err(io(path))?;
        let data_offset = match pre[6] {
            1 => 10 + u64::from(u16::from_le_bytes([pre[8], pre[9]])),
            _ => 12 + u64::from(u32::from_le_bytes([pre[8], pre[9], pre[10], pre[11]])),
        };
        let len = file.metadata().map_err(io(path))?.len();
        let bytes = c
            .checked_mul(h)
            .and_then(|n| n.checked_mul(w))
            .and_then(|n| n.checked_mul(4))
            .and_then(|n| (n as u64).checked_add(data_offset));
        if bytes != Some(len) {
            return Err(bad(format!(
                "{len} bytes do not hold a {c} x {h} x {w} float32 array"
            )));
        }
        Ok(Self {
            path: path.to_owned(),
            file,
            data_offset,
            shape: (c, w, h),
        })
    }
}

impl SemanticRows for NpyRows {
    fn shape(&self) -> (usize, usize, usize) {
        self.shape
    }

    fn rows(&mut self, r0: usize, r1: usize) -> Result<Layers> {
        use std::io::{Read, Seek, SeekFrom};
        let (c, w, h) = self.shape;
        let (r0, r1) = (r0.min(h), r1.min(h).max(r0.min(h)));
        let n = (r1 - r0) * w;
        let mut bytes = vec![0u8; 4 * n];
        let mut data = Vec::with_capacity(c * n);
        for ch in 0..c {
            let at = self.data_offset + 4 * ((ch * h + r0) * w) as u64;
            self.file
                .seek(SeekFrom::Start(at))
                .and_then(|_| self.file.read_exact(&mut bytes))
                .map_err(io(&self.path))?;
            data.extend(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            );
        }
        Layers::from_vec(c, w, r1 - r0, data).ok_or_else(|| DatasetError::Array {
            path: self.path.clone(),
            message: "band does not match its shape".into(),
        })
    }
}

/// Reads a little- or big-endian f32 (or f64) C-order `.npy` file.
pub fn read_npy(path: &Path) -> Result<(Vec<usize>, Vec<f32>)> {
    let file = File::open(path).map_err(io(path))?;
    let npy = npyz::NpyFile::new(BufReader::new(file)).map_err(io(path))?;
    let bad = |message: String| DatasetError::Array {
        path: path.to_owned(),
        message,
    };
    if npy.order() != npyz::Order::C && npy.shape().len() > 1 {
        return Err(bad(
            "Fortran-order arrays are not supported; save with C order".into(),
        ));
    }
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let dtype = npy.dtype();
    let descr = npy.dtype().descr();
    let data = match descr.trim_matches('\'') {
        "<f4" | ">f4" => npy.into_vec::<f32>().map_err(io(path))?,
        "<f8" | ">f8" => npy
            .into_vec::<f64>()
            .map_err(io(path))?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        other => {
            return Err(bad(format!(
                "dtype {other} ({dtype:?}) is not float32 or float64"
            )))
        }
    };
    Ok((shape, data))
}

/// Everything of a scene but its semantics: what an importer that writes
/// the semantics band by band ([`DatasetWriter::add_streamed`]) hands over
/// after them.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneParts {
    pub meta: SceneMeta,
    pub occupancy: Option<Grid>,
    pub dwell: Option<Grid>,
    pub stops: Option<Grid>,
    pub speed: Option<Grid>,
    pub reference: Option<image::RgbImage>,
}

impl SceneParts {
    pub fn with_semantics(self, semantics: Layers) -> Scene {
        Scene {
            meta: self.meta,
            semantics,
            occupancy: self.occupancy,
            dwell: self.dwell,
            stops: self.stops,
            speed: self.speed,
            reference: self.reference,
        }
    }
}

/// Where a map's semantics go as they are made, a band of rows at a time,
/// top to bottom.
pub trait LayersSink {
    /// The whole map's shape, before the first band.
    fn begin(&mut self, channels: usize, width: usize, height: usize) -> Result<()>;
    /// Every channel of rows `first_row..first_row + band.height()`.
    fn rows(&mut self, first_row: usize, band: &Layers) -> Result<()>;
}

/// Collects the bands into one [`Layers`] in memory.
#[derive(Debug, Default)]
pub struct LayersInMemory(pub Option<Layers>);

impl LayersSink for LayersInMemory {
    fn begin(&mut self, channels: usize, width: usize, height: usize) -> Result<()> {
        self.0 = Some(Layers::zeros(channels, width, height));
        Ok(())
    }

    fn rows(&mut self, first_row: usize, band: &Layers) -> Result<()> {
        let Some(out) = self.0.as_mut() else {
            return Ok(());
        };
        let w = out.width();
        for c in 0..band.channels().min(out.channels()) {
            let src = band.channel(c);
            out.channel_mut(c)[first_row * w..first_row * w + src.len()].copy_from_slice(src);
        }
        Ok(())
    }
}

/// Writes a `[C, H, W]` f32 `.npy` a band of rows at a time (the bytes
/// [`write_npy`] writes for the whole array), so a map's semantics are
/// never whole in memory. [`LayersNpyWriter::finish`] checks that every row
/// was written.
pub struct LayersNpyWriter {
    path: PathBuf,
    file: Option<File>,
    shape: (usize, usize, usize),
    header_len: u64,
    rows_done: usize,
}

impl LayersNpyWriter {
    /// A writer for `path`; the file is made by [`LayersSink::begin`].
    pub fn new(path: &Path) -> Self {
        Self {
            path: path.to_owned(),
            file: None,
            shape: (0, 0, 0),
            header_len: 0,
            rows_done: 0,
        }
    }

    /// Checks that every row was written (the file is unbuffered: each band
    /// is in it when [`LayersSink::rows`] returns).
    pub fn finish(self) -> Result<()> {
        let (_, _, h) = self.shape;
        if self.file.is_none() {
            return Err(self.array_error("no rows were written".into()));
        }
        if self.rows_done != h {
            return Err(self.array_error(format!("{} of {h} rows were written", self.rows_done)));
        }
        Ok(())
    }

    fn array_error(&self, message: String) -> DatasetError {
        DatasetError::Array {
            path: self.path.clone(),
            message,
        }
    }
}

impl LayersSink for LayersNpyWriter {
    fn begin(&mut self, channels: usize, width: usize, height: usize) -> Result<()> {
        let shape = [channels as u64, height as u64, width as u64];
        let mut header = Vec::new();
        // npyz's own header for this shape: the file is then write_npy's.
        drop(
            npyz::WriteOptions::<f32>::new()
                .default_dtype()
                .shape(&shape)
                .writer(&mut header)
                .begin_nd()
                .map_err(io(&self.path))?,
        );
        let mut file = File::create(&self.path).map_err(io(&self.path))?;
        std::io::Write::write_all(&mut file, &header).map_err(io(&self.path))?;
        let bytes = (channels * width * height) as u64 * 4;
        file.set_len(header.len() as u64 + bytes)
            .map_err(io(&self.path))?;
        self.file = Some(file);
        self.shape = (channels, width, height);
        self.header_len = header.len() as u64;
        self.rows_done = 0;
        Ok(())
    }

    fn rows(&mut self, first_row: usize, band: &Layers) -> Result<()> {
        use std::io::{Seek, SeekFrom, Write};
        let (c, w, h) = self.shape;
        if (band.channels(), band.width()) != (c, w)
            || first_row != self.rows_done
            || first_row + band.height() > h
        {
            return Err(self.array_error(format!(
                "band of [{}, {}, {}] at row {first_row} does not continue [{c}, {h}, {w}] after row {}",
                band.channels(),
                band.height(),
                band.width(),
                self.rows_done
            )));
        }
        let Some(file) = self.file.as_mut() else {
            return Err(self.array_error("rows before the shape".into()));
        };
        let mut bytes = Vec::with_capacity(band.height() * w * 4);
        for ch in 0..c {
            bytes.clear();
            bytes.extend(band.channel(ch).iter().flat_map(|v| v.to_le_bytes()));
            let offset = self.header_len + ((ch * h + first_row) * w) as u64 * 4;
            file.seek(SeekFrom::Start(offset)).map_err(io(&self.path))?;
            file.write_all(&bytes).map_err(io(&self.path))?;
        }
        self.rows_done += band.height();
        Ok(())
    }
}

/// Lists the scenes of a dataset directory (sub-directories with a
/// `scene.toml`), sorted by name.
pub fn list_scenes(dataset: &Path) -> Result<Vec<String>> {
    if !dataset.is_dir() {
        return Err(DatasetError::NotADataset {
            path: dataset.to_owned(),
        });
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dataset).map_err(io(dataset))? {
        let entry = entry.map_err(io(dataset))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if valid_name(&name) && entry.path().join("scene.toml").is_file() {
            names.push(name);
        }
    }
    if names.is_empty() {
        return Err(DatasetError::Empty {
            path: dataset.to_owned(),
        });
    }
    names.sort();
    Ok(names)
}

/// Writes scenes into a dataset directory all-or-nothing: scenes are staged
/// in a hidden directory inside the dataset and moved into place by
/// [`DatasetWriter::commit`]. Dropping the writer without committing
/// removes the staging directory, so an error leaves the dataset as it was.
/// Scenes already in the dataset are kept (the commit fails, naming them)
/// unless the writer was made with [`DatasetWriter::overwrite`].
pub struct DatasetWriter {
    root: PathBuf,
    staging: Option<tempfile::TempDir>,
    names: Vec<String>,
    overwrite: bool,
    /// The dataset directory did not exist before: a writer dropped without
    /// a commit removes it again, so a failed import leaves no directory.
    created_root: bool,
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if let Some(staging) = self.staging.take() {
            drop(staging);
            if self.created_root {
                // Only if empty: never anything someone else put there.
                let _ = std::fs::remove_dir(&self.root);
            }
        }
    }
}

impl DatasetWriter {
    /// A writer that refuses to replace existing scenes.
    pub fn create(root: &Path) -> Result<Self> {
        let created_root = !root.exists();
        std::fs::create_dir_all(root).map_err(io(root))?;
        let staging = tempfile::Builder::new()
            .prefix(".staging-")
            .tempdir_in(root)
            .map_err(io(root))?;
        Ok(Self {
            root: root.to_owned(),
            staging: Some(staging),
            names: Vec::new(),
            overwrite: false,
            created_root,
        })
    }

    /// Whether the commit replaces scenes of the same name already in the dataset.
    pub fn overwrite(mut self, overwrite: bool) -> Self {
        self.overwrite = overwrite;
        self
    }

    /// Stages one scene.
    pub fn add(&mut self, scene: &Scene) -> Result<()> {
        let name = &scene.meta.name;
        if self.names.contains(name) {
            return Err(DatasetError::Duplicate(name.clone()));
        }
        let staging = self.staging.as_ref().map(|s| s.path().to_owned());
        let dir = staging.unwrap_or_default().join(name);
        scene.write_into(&dir)?;
        self.names.push(name.clone());
        Ok(())
    }

    /// Stages one scene whose semantics are written as they are made:
    /// `make(sink)` writes them band by band into the staged
    /// `semantics.npy` and returns the scene's other parts, which are checked
    /// against them and written beside. Memory is one band, not the map.
    pub fn add_streamed<E: From<DatasetError>>(
        &mut self,
        name: &str,
        make: impl FnOnce(&mut dyn LayersSink) -> std::result::Result<SceneParts, E>,
    ) -> std::result::Result<SceneParts, E> {
        if self.names.iter().any(|n| n == name) {
            return Err(DatasetError::Duplicate(name.to_owned()).into());
        }
        if !valid_name(name) {
            return Err(DatasetError::BadName(name.to_owned()).into());
        }
        let staging = self.staging.as_ref().map(|s| s.path().to_owned());
        let dir = staging.unwrap_or_default().join(name);
        std::fs::create_dir_all(&dir).map_err(|e| DatasetError::from(io(&dir)(e)))?;
        let mut sink = LayersNpyWriter::new(&dir.join("semantics.npy"));
        let parts = make(&mut sink)?;
        let shape = sink.shape;
        sink.finish()?;
        let m = &parts.meta;
        if m.name != name || shape != (m.class_set.len(), m.width, m.height) {
            return Err(DatasetError::Inconsistent {
                name: m.name.clone(),
                message: format!(
                    "semantics written as [{}, {}, {}] for scene \"{name}\", declared [{}, {}, {}]",
                    shape.0,
                    shape.2,
                    shape.1,
                    m.class_set.len(),
                    m.height,
                    m.width
                ),
            }
            .into());
        }
        let grids = named_grids([&parts.occupancy, &parts.dwell, &parts.stops, &parts.speed]);
        check_grids(m, grids)?;
        write_scene_files(&dir, m, grids, parts.reference.as_ref())?;
        self.names.push(name.to_owned());
        Ok(parts)
    }

    /// Moves every staged scene into the dataset. Scenes of the same name are
    /// replaced if the writer overwrites; otherwise nothing moves and the
    /// error names every clash.
    pub fn commit(mut self) -> Result<Vec<String>> {
        let Some(staging) = self.staging.take() else {
            return Ok(Vec::new());
        };
        if !self.overwrite {
            let clashes: Vec<String> = (self.names.iter())
                .filter(|n| self.root.join(n).exists())
                .cloned()
                .collect();
            if !clashes.is_empty() {
                return Err(DatasetError::Exists {
                    path: self.root.clone(),
                    names: clashes,
                });
            }
        }
        for name in &self.names {
            let target = self.root.join(name);
            if target.exists() {
                // Move the old scene aside first so the swap is two renames.
                let old = staging.path().join(format!(".old-{name}"));
                std::fs::rename(&target, &old).map_err(io(&target))?;
            }
            std::fs::rename(staging.path().join(name), &target).map_err(io(&target))?;
        }
        drop(staging);
        Ok(std::mem::take(&mut self.names))
    }
}

/// Writes one scene atomically (see [`DatasetWriter`]), replacing a scene of
/// the same name if `overwrite`.
pub fn write_scene(dataset: &Path, scene: &Scene, overwrite: bool) -> Result<()> {
    let mut w = DatasetWriter::create(dataset)?.overwrite(overwrite);
    w.add(scene)?;
    w.commit().map(|_| ())
}

/// The unit a fold (or a cross-fitted prior) leaves out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroupBy {
    /// Only the test map (the paper's leave-one-map-out).
    #[default]
    Map,
    /// The test map and every other map of the same scene ([`scene_of`]).
    Scene,
}

impl GroupBy {
    /// Whether maps `a` and `b` fall in one group: the same map, or under
    /// `Scene` two views of the same place.
    pub fn same_group(self, a: &str, b: &str) -> bool {
        match self {
            GroupBy::Map => a == b,
            GroupBy::Scene => scene_of(a) == scene_of(b),
        }
    }
}

impl std::str::FromStr for GroupBy {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "map" => Ok(GroupBy::Map),
            "scene" => Ok(GroupBy::Scene),
            other => Err(format!("unknown grouping \"{other}\": use map or scene")),
        }
    }
}

/// The place a map shows: its name without the trailing video number
/// (`stanford_coupa3` and `stanford_coupa0` are both `stanford_coupa`;
/// a name without digits is its own place).
pub fn scene_of(map: &str) -> &str {
    let stem = map.trim_end_matches(|c: char| c.is_ascii_digit());
    if stem.is_empty() {
        map
    } else {
        stem
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn tiny_scene(name: &str) -> Scene {
        let set = ClassSet::ynet5();
        let (w, h) = (4, 3);
        let mut sem = Layers::zeros(set.len(), w, h);
        sem.channel_mut(0).iter_mut().for_each(|v| *v = 1.0);
        let occ = Grid::from_vec(w, h, (0..12).map(|i| i as f32 / 66.0).collect()).unwrap();
        Scene {
            meta: SceneMeta {
                name: name.into(),
                cell_m: 0.4,
                width: w,
                height: h,
                track_count: Some(3),
                class_set: set,
                provenance: Provenance {
                    source: "test".into(),
                    ..Default::default()
                },
            },
            semantics: sem,
            occupancy: Some(occ.clone()),
            dwell: None,
            stops: None,
            speed: Some(occ),
            reference: Some(image::RgbImage::new(8, 6)),
        }
    }

    #[test]
    fn scene_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let scene = tiny_scene("a");
        write_scene(dir.path(), &scene, false).unwrap();
        let back = Scene::read(&dir.path().join("a")).unwrap();
        assert_eq!(back, scene);
        assert_eq!(list_scenes(dir.path()).unwrap(), ["a"]);
        // Nothing but the scene is left behind.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn semantics_read_by_rows_equal_the_whole_array_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.npy");
        let data: Vec<f32> = (0..2 * 5 * 3).map(|i| i as f32).collect();
        write_npy(&p, &[2, 5, 3], &data).unwrap();
        let whole = Layers::from_vec(2, 3, 5, data).unwrap();
        let mut rows = NpyRows::open(&p).unwrap();
        assert_eq!(rows.shape(), (2, 3, 5));
        assert_eq!(rows.rows(1, 4).unwrap(), whole.window(0, 1, 3, 3));
        assert_eq!(rows.rows(0, 5).unwrap(), whole);
        // Past the end: clamped to the map.
        assert_eq!(rows.rows(4, 9).unwrap().height(), 1);
        let mut mem = &whole;
        assert_eq!(mem.rows(2, 3).unwrap(), whole.window(0, 2, 3, 1));
        // A grid is not a [C, H, W] stack; a truncated file does not hold its shape.
        let g = dir.path().join("g.npy");
        write_npy(&g, &[5, 3], &[0.0; 15]).unwrap();
        let e = NpyRows::open(&g).err().unwrap().to_string();
        assert!(e.contains("g.npy") && e.contains("[C, H, W]"), "{e}");
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 4]).unwrap();
        let e = NpyRows::open(&p).err().unwrap().to_string();
        assert!(e.contains("s.npy") && e.contains("do not hold"), "{e}");
    }

    #[test]
    fn semantics_written_by_bands_are_write_npy_bytes_and_bad_bands_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let whole = Layers::from_vec(3, 4, 7, (0..84).map(|i| i as f32 * 0.5).collect()).unwrap();
        let a = dir.path().join("a.npy");
        write_npy(&a, &[3, 7, 4], whole.data()).unwrap();
        let b = dir.path().join("b.npy");
        let mut w = LayersNpyWriter::new(&b);
        w.begin(3, 4, 7).unwrap();
        for (r0, r1) in [(0, 2), (2, 3), (3, 7)] {
            w.rows(r0, &whole.window(0, r0, 4, r1 - r0)).unwrap();
        }
        w.finish().unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let mut mem = LayersInMemory::default();
        mem.begin(3, 4, 7).unwrap();
        mem.rows(0, &whole.window(0, 0, 4, 5)).unwrap();
        mem.rows(5, &whole.window(0, 5, 4, 2)).unwrap();
        assert_eq!(mem.0.as_ref(), Some(&whole));
        // Out of order, the wrong width, or rows missing at the end: named errors.
        let mut w = LayersNpyWriter::new(&b);
        w.begin(3, 4, 7).unwrap();
        let e = w
            .rows(2, &whole.window(0, 2, 4, 1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("b.npy") && e.contains("at row 2"), "{e}");
        let e = w
            .rows(0, &whole.window(0, 0, 3, 1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not continue"), "{e}");
        w.rows(0, &whole.window(0, 0, 4, 6)).unwrap();
        let e = w.finish().unwrap_err().to_string();
        assert!(e.contains("6 of 7 rows"), "{e}");
    }

    #[test]
    fn npy_header_is_numpy_compatible() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npy");
        write_npy(&p, &[2, 3], &[0., 1., 2., 3., 4., 5.]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..6], b"\x93NUMPY");
        let header: String = String::from_utf8_lossy(&bytes[10..])
            .chars()
            .filter(|c| !c.is_whitespace())
            .collect();
        assert!(header.contains("'descr':'<f4'"), "{header}");
        assert!(header.contains("'shape':(2,3"), "{header}");
        assert!(header.contains("'fortran_order':False"), "{header}");
        assert_eq!(
            read_npy(&p).unwrap(),
            (vec![2, 3], vec![0., 1., 2., 3., 4., 5.])
        );
    }

    #[test]
    fn failed_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = DatasetWriter::create(dir.path()).unwrap();
        w.add(&tiny_scene("good")).unwrap();
        let mut bad = tiny_scene("bad");
        bad.occupancy = Some(Grid::zeros(2, 2));
        let err = w.add(&bad).unwrap_err();
        assert!(err.to_string().contains("occupancy is 2x2"), "{err}");
        drop(w);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        // A dataset directory the writer made is gone again.
        let new = dir.path().join("new");
        let mut w = DatasetWriter::create(&new).unwrap();
        assert!(w.add(&bad).is_err());
        drop(w);
        assert!(!new.exists());
    }

    #[test]
    fn commit_refuses_existing_scene_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        write_scene(dir.path(), &tiny_scene("a"), false).unwrap();
        let mut w = DatasetWriter::create(dir.path()).unwrap();
        w.add(&tiny_scene("b")).unwrap();
        let mut a = tiny_scene("a");
        a.meta.track_count = Some(99);
        w.add(&a).unwrap();
        let err = w.commit().unwrap_err();
        assert!(
            matches!(&err, DatasetError::Exists { names, .. } if names == &["a"]),
            "{err}"
        );
        assert!(err.to_string().contains("--overwrite"), "{err}");
        // Neither the new scene nor staging is left; the old scene is intact.
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(left, ["a"]);
        assert_ne!(
            Scene::read(&dir.path().join("a")).unwrap().meta.track_count,
            Some(99)
        );
    }

    #[test]
    fn commit_replaces_existing_scene_when_overwriting() {
        let dir = tempfile::tempdir().unwrap();
        write_scene(dir.path(), &tiny_scene("a"), false).unwrap();
        let mut s = tiny_scene("a");
        s.meta.track_count = Some(99);
        write_scene(dir.path(), &s, true).unwrap();
        assert_eq!(
            Scene::read(&dir.path().join("a")).unwrap().meta.track_count,
            Some(99)
        );
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
