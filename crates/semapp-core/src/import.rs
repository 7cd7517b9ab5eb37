//! Importers from the layouts users download into native [`Scene`]s:
//! the semapp2 authors' `maps/` folders, and raw SDD (OpenTraj layout) with
//! Y-Net's 5-class masks.

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::dataset::{LayersInMemory, LayersSink, Provenance, Scene, SceneMeta, SceneParts};
use crate::grid::{cells_that_fit, Layers};
use crate::io::at as io;
use crate::priors::{build_priors, AuthorsGrids, GridSpec, PriorOptions, Priors, PriorsBuilder};
use crate::semantics::{
    load_colour_map, load_index_map, ClassSet, ColourTolerance, LabelMap, SemanticsError,
    SHADED_AREA,
};
use crate::tracks::{
    read_tracks, stream_tracks, SddOptions, SddScales, Streamed, TrackFormat, TrackSet, TracksError,
};

#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Semantics(#[from] SemanticsError),
    #[error(transparent)]
    Tracks(#[from] TracksError),
    #[error(transparent)]
    Priors(#[from] crate::priors::PriorsError),
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error(transparent)]
    Dataset(#[from] crate::dataset::DatasetError),
    #[error("{path}:{line}: {message}")]
    Syntax {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: no row for map \"{map}\"")]
    NoScale { path: PathBuf, map: String },
    #[error("{path}: cannot read image: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{path}: {message}")]
    Layout { path: PathBuf, message: String },
    #[error("{path}: the map is {mw}x{mh} pixels but scales.csv says {sw}x{sh}")]
    SizeMismatch {
        path: PathBuf,
        mw: u32,
        mh: u32,
        sw: u32,
        sh: u32,
    },
}

type Result<T> = std::result::Result<T, ImportError>;

/// Settings shared by the importers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImportOptions {
    /// Target cell size in metres (the paper works at about 0.4 m).
    pub cell_m: f64,
    pub tolerance: ColourTolerance,
    pub priors: PriorOptions,
    /// Pixels per cell of the stored reference image (0: store none;
    /// fewer on a map too large for [`REFERENCE_MAX_PIXELS`]).
    pub reference_px_per_cell: u32,
}

/// The most pixels a scene's reference image is given: a picture to look
/// at, not data; a city-sized map at 4 pixels per cell would take minutes
/// and gigabytes to resample and encode.
pub const REFERENCE_MAX_PIXELS: usize = 1 << 24;

/// Pixels per cell of the reference image of `spec`: at most `wanted`, and
/// no more than [`REFERENCE_MAX_PIXELS`] in all (0: none fits).
fn reference_px(wanted: u32, spec: &GridSpec) -> u32 {
    let cells = spec.width * spec.height;
    (0..=wanted)
        .rev()
        .find(|&px| cells * (px as usize).pow(2) <= REFERENCE_MAX_PIXELS)
        .unwrap_or(0)
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            cell_m: 0.4,
            tolerance: ColourTolerance::default(),
            priors: PriorOptions::default(),
            reference_px_per_cell: 4,
        }
    }
}

/// One row of the semapp2 `scales.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct MapScale {
    pub map: String,
    pub map_width: u32,
    pub map_height: u32,
    pub map_m_per_px: f64,
    /// Metres per cell of the authors' ground-truth grids (absent: no ground truth).
    pub grid_m_per_cell: Option<f64>,
}

/// Reads `scales.csv` (header row naming the columns; `map`,
/// `map_width`, `map_height`, `map_m_per_px`, `grid_m_per_cell` are used).
pub fn read_map_scales(path: &Path) -> Result<Vec<MapScale>> {
    let text = crate::io::read_to_string(path)?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let syntax = |line: usize, message: String| ImportError::Syntax {
        path: path.to_owned(),
        line,
        message,
    };
    let (_, header) = lines.next().ok_or_else(|| syntax(1, "empty file".into()))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &str| {
        cols.iter()
            .position(|c| *c == name)
            .ok_or_else(|| syntax(1, format!("header has no column \"{name}\"")))
    };
    let (cm, cw, ch, cmpp, cg) = (
        col("map")?,
        col("map_width")?,
        col("map_height")?,
        col("map_m_per_px")?,
        col("grid_m_per_cell")?,
    );
    let mut out = Vec::new();
    for (i, line) in lines {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != cols.len() {
            return Err(syntax(
                i + 1,
                format!("{} fields where the header has {}", f.len(), cols.len()),
            ));
        }
        let num = |k: usize| -> Result<f64> {
            f[k].parse::<f64>()
                .ok()
                .filter(|v| *v > 0.0 && v.is_finite())
                .ok_or_else(|| {
                    syntax(
                        i + 1,
                        format!("{} \"{}\" is not a positive number", cols[k], f[k]),
                    )
                })
        };
        out.push(MapScale {
            map: f[cm].to_owned(),
            map_width: num(cw)? as u32,
            map_height: num(ch)? as u32,
            map_m_per_px: num(cmpp)?,
            grid_m_per_cell: if f[cg].is_empty() {
                None
            } else {
                Some(num(cg)?)
            },
        });
    }
    Ok(out)
}

/// Names a labelmap-derived set after the built-in it equals, if any.
fn class_set_for(labelmap: &LabelMap, folder: &str) -> ClassSet {
    let set = ClassSet::from_labelmap(folder, labelmap, &[SHADED_AREA]);
    for builtin in [ClassSet::sdd13(), ClassSet::sdd9()] {
        if builtin.channels == set.channels {
            return builtin;
        }
    }
    set
}

/// Crops `img` (at `m_per_px`) to the grid's extent and resamples it to
/// `px_per_cell` pixels per cell.
fn grid_reference(
    img: &image::RgbImage,
    m_per_px: f64,
    spec: &GridSpec,
    px_per_cell: u32,
) -> image::RgbImage {
    let w = ((spec.width as f64 * spec.cell_m / m_per_px).round() as u32).min(img.width());
    let h = ((spec.height as f64 * spec.cell_m / m_per_px).round() as u32).min(img.height());
    let sub = image::imageops::crop_imm(img, 0, 0, w.max(1), h.max(1)).to_image();
    image::imageops::resize(
        &sub,
        spec.width as u32 * px_per_cell,
        spec.height as u32 * px_per_cell,
        image::imageops::FilterType::Triangle,
    )
}

fn read_reference(path: &Path) -> Result<image::RgbImage> {
    Ok(image::open(path)
        .map_err(|source| ImportError::Image {
            path: path.to_owned(),
            source,
        })?
        .into_rgb8())
}

/// Imports every map folder of a semapp2 class-set directory
/// (`maps/12semantics` or `maps/semantics`): `<map>/<map>_colors.png`,
/// optional `<map>_shades.png`, `reference.png` and
/// `humandensity-<map>-{new,stop,vel}.csv`. Maps without the CSVs become
/// prediction-only scenes. Maps are processed in parallel; `progress` is
/// called once per finished map.
pub fn import_semapp2(
    maps_dir: &Path,
    scales_csv: &Path,
    opts: &ImportOptions,
    progress: &(dyn Fn(&str, usize) + Sync),
) -> Result<Vec<Scene>> {
    let labelmap_path = maps_dir.join("labelmap.txt");
    let labelmap = LabelMap::read(&labelmap_path)?;
    let folder = maps_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "semapp2".into());
    let set = class_set_for(&labelmap, &folder);
    let scales = read_map_scales(scales_csv)?;
    let mut maps = Vec::new();
    for entry in std::fs::read_dir(maps_dir).map_err(io(maps_dir))? {
        let entry = entry.map_err(io(maps_dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if entry.path().join(format!("{name}_colors.png")).is_file() {
            maps.push(name);
        }
    }
    if maps.is_empty() {
        return Err(ImportError::Layout {
            path: maps_dir.to_owned(),
            message: "no <map>/<map>_colors.png folders found".into(),
        });
    }
    maps.sort();
    maps.par_iter()
        .map(|name| {
            let scale =
                scales
                    .iter()
                    .find(|s| &s.map == name)
                    .ok_or_else(|| ImportError::NoScale {
                        path: scales_csv.to_owned(),
                        map: name.clone(),
                    })?;
            let scene = import_semapp2_map(maps_dir, name, scale, &set, opts, scales_csv)?;
            progress(name, maps.len());
            Ok(scene)
        })
        .collect()
}

fn import_semapp2_map(
    maps_dir: &Path,
    name: &str,
    scale: &MapScale,
    set: &ClassSet,
    opts: &ImportOptions,
    scales_csv: &Path,
) -> Result<Scene> {
    let dir = maps_dir.join(name);
    let colors = dir.join(format!("{name}_colors.png"));
    let mut pm = load_colour_map(&colors, set, opts.tolerance)?;
    if (pm.width, pm.height) != (scale.map_width, scale.map_height) {
        return Err(ImportError::SizeMismatch {
            path: colors,
            mw: pm.width,
            mh: pm.height,
            sw: scale.map_width,
            sh: scale.map_height,
        });
    }
    let mut files = vec![colors.display().to_string()];
    let shades = dir.join(format!("{name}_shades.png"));
    if set.index_of(SHADED_AREA).is_some() && shades.is_file() {
        pm.add_overlay(set, SHADED_AREA, &shades)?;
        files.push(shades.display().to_string());
    }
    let semantics = pm.rasterize(set, scale.map_m_per_px, opts.cell_m)?;
    let spec = GridSpec {
        width: semantics.width(),
        height: semantics.height(),
        cell_m: opts.cell_m,
    };
    let (mut occupancy, mut stops, mut speed) = (None, None, None);
    let occ_csv = dir.join(format!("humandensity-{name}-new.csv"));
    if let (Some(grid_m), true) = (scale.grid_m_per_cell, occ_csv.is_file()) {
        let grids = AuthorsGrids::read(&dir, name, grid_m)?;
        let p = grids.to_priors(&spec, &opts.priors.smoothing);
        occupancy = Some(p.occupancy);
        stops = Some(p.stops);
        speed = Some(p.speed);
        files.push(occ_csv.display().to_string());
    }
    let ref_path = dir.join("reference.png");
    let px = reference_px(opts.reference_px_per_cell, &spec);
    let reference = if px > 0 && ref_path.is_file() {
        let img = read_reference(&ref_path)?;
        Some(grid_reference(&img, scale.map_m_per_px, &spec, px))
    } else {
        None
    };
    let mut notes = format!("scales from {}", scales_csv.display());
    if pm.snapped_off_legend > 0 {
        notes.push_str(&format!(
            "; {} off-legend pixels snapped leniently",
            pm.snapped_off_legend
        ));
    }
    Ok(Scene {
        meta: SceneMeta {
            name: name.to_owned(),
            cell_m: opts.cell_m,
            width: spec.width,
            height: spec.height,
            track_count: None,
            class_set: set.clone(),
            provenance: Provenance {
                source: "semapp2-maps".into(),
                files,
                metres_per_pixel: Some(scale.map_m_per_px),
                notes,
            },
        },
        semantics,
        occupancy,
        dwell: None,
        stops,
        speed,
        reference,
    })
}

/// Imports raw SDD videos (OpenTraj layout: `<sdd>/<scene>/video<n>/annotations.txt`,
/// `<sdd>/estimated_scales.yaml`) that have a Y-Net mask
/// `<masks>/<scene>_<n>_mask.png`; ground truth is built from the
/// trajectories of the agents whose label is in `labels`. Scenes are named
/// `<scene>_<n>`.
pub fn import_sdd(
    sdd_dir: &Path,
    masks_dir: &Path,
    labels: &[String],
    opts: &ImportOptions,
    progress: &(dyn Fn(&str, usize) + Sync),
) -> Result<Vec<Scene>> {
    let scales = SddScales::read(&sdd_dir.join("estimated_scales.yaml"))?;
    let mut videos = Vec::new();
    for scene in std::fs::read_dir(sdd_dir).map_err(io(sdd_dir))? {
        let scene = scene.map_err(io(sdd_dir))?;
        if !scene.path().is_dir() {
            continue;
        }
        let scene_name = scene.file_name().to_string_lossy().into_owned();
        for video in std::fs::read_dir(scene.path()).map_err(io(&scene.path()))? {
            let video = video.map_err(io(&scene.path()))?;
            let vname = video.file_name().to_string_lossy().into_owned();
            let Some(n) = vname.strip_prefix("video") else {
                continue;
            };
            if video.path().join("annotations.txt").is_file() {
                videos.push((scene_name.clone(), vname.clone(), n.to_owned()));
            }
        }
    }
    if videos.is_empty() {
        return Err(ImportError::Layout {
            path: sdd_dir.to_owned(),
            message: "no <scene>/video<n>/annotations.txt found".into(),
        });
    }
    videos.sort();
    let set = ClassSet::ynet5();
    let results: Vec<Option<Scene>> = videos
        .par_iter()
        .map(|(scene, video, n)| -> Result<Option<Scene>> {
            let mask = masks_dir.join(format!("{scene}_{n}_mask.png"));
            if !mask.is_file() {
                return Ok(None);
            }
            let name = format!("{scene}_{n}");
            let mpp = scales.get(scene, video)?;
            let vdir = sdd_dir.join(scene).join(video);
            let ann = vdir.join("annotations.txt");
            let pm = load_index_map(&mask, &set)?;
            let semantics = pm.rasterize(&set, mpp, opts.cell_m)?;
            let spec = GridSpec {
                width: cells_that_fit(pm.width as usize, mpp, opts.cell_m),
                height: cells_that_fit(pm.height as usize, mpp, opts.cell_m),
                cell_m: opts.cell_m,
            };
            let format = TrackFormat::Sdd(SddOptions {
                labels: labels.to_vec(),
                ..SddOptions::pedestrians(mpp)
            });
            let priors = priors_from_file(&ann, &format, &spec, &opts.priors)?;
            let ref_path = vdir.join("reference.jpg");
            let px = reference_px(opts.reference_px_per_cell, &spec);
            let reference = if px > 0 && ref_path.is_file() {
                Some(grid_reference(&read_reference(&ref_path)?, mpp, &spec, px))
            } else {
                None
            };
            progress(&name, videos.len());
            Ok(Some(Scene {
                meta: SceneMeta {
                    name,
                    cell_m: opts.cell_m,
                    width: spec.width,
                    height: spec.height,
                    track_count: Some(priors.track_count),
                    class_set: set.clone(),
                    provenance: Provenance {
                        source: "sdd-annotations".into(),
                        files: vec![ann.display().to_string(), mask.display().to_string()],
                        metres_per_pixel: Some(mpp),
                        notes: format!("labels: {}", labels.join(", ")),
                    },
                },
                semantics,
                occupancy: Some(priors.occupancy),
                dwell: Some(priors.dwell),
                stops: Some(priors.stops),
                speed: Some(priors.speed),
                reference,
            }))
        })
        .collect::<Result<_>>()?;
    let scenes: Vec<Scene> = results.into_iter().flatten().collect();
    if scenes.is_empty() {
        return Err(ImportError::Layout {
            path: masks_dir.to_owned(),
            message: "no <scene>_<n>_mask.png matches an annotated video".into(),
        });
    }
    Ok(scenes)
}

/// Where the trajectories of a bare map come from.
#[derive(Debug, Clone)]
pub enum TrackSource {
    /// `track_id,t_s,x_m,y_m`, metres in the map frame.
    Csv(PathBuf),
    /// An SDD `annotations.txt` whose pixels are `metres_per_pixel` metres
    /// (the video's scale, which may differ from the map image's).
    Sdd {
        path: PathBuf,
        metres_per_pixel: f64,
        labels: Vec<String>,
    },
}

impl TrackSource {
    /// All tracks in memory, rows in any order.
    pub fn read(&self) -> Result<TrackSet> {
        Ok(read_tracks(self.path(), &self.format())?)
    }

    /// The ground truth on `spec`, the file streamed a track at a time.
    pub fn build_priors(&self, spec: &GridSpec, opts: &PriorOptions) -> Result<Priors> {
        priors_from_file(self.path(), &self.format(), spec, opts)
    }

    fn format(&self) -> TrackFormat {
        match self {
            TrackSource::Csv(_) => TrackFormat::Csv,
            TrackSource::Sdd {
                metres_per_pixel,
                labels,
                ..
            } => TrackFormat::Sdd(SddOptions {
                labels: labels.clone(),
                ..SddOptions::pedestrians(*metres_per_pixel)
            }),
        }
    }

    fn path(&self) -> &Path {
        match self {
            TrackSource::Csv(p) => p,
            TrackSource::Sdd { path, .. } => path,
        }
    }
}

/// Ground truth from a trajectory file, streamed a track at a time when its
/// rows are grouped by track (SDD's are), else read whole.
fn priors_from_file(
    path: &Path,
    format: &TrackFormat,
    spec: &GridSpec,
    opts: &PriorOptions,
) -> Result<Priors> {
    let mut builder = PriorsBuilder::new(spec, opts);
    match stream_tracks(path, format, |track| builder.add(&track))? {
        Streamed::Tracks(_) => Ok(builder.finish()),
        Streamed::Ungrouped { .. } => {
            drop(builder);
            Ok(build_priors(&read_tracks(path, format)?, spec, opts))
        }
    }
}

/// A single map given file by file (any colour or index PNG with its class set).
#[derive(Debug, Clone)]
pub struct MapSource {
    pub name: String,
    pub map: PathBuf,
    pub class_set: ClassSet,
    pub metres_per_pixel: f64,
    /// Overlay PNG for the "shaded area" channel, if the class set has one.
    pub shades: Option<PathBuf>,
    pub tracks: Option<TrackSource>,
    pub reference: Option<PathBuf>,
}

/// Imports one bare map; ground truth is built when tracks are given.
pub fn import_map(src: &MapSource, opts: &ImportOptions) -> Result<Scene> {
    let mut semantics = LayersInMemory::default();
    let parts = import_map_streamed(src, opts, &mut semantics)?;
    let (c, w, h) = (
        parts.meta.class_set.len(),
        parts.meta.width,
        parts.meta.height,
    );
    Ok(parts.with_semantics(semantics.0.unwrap_or_else(|| Layers::zeros(c, w, h))))
}

/// [`import_map`] with the semantics handed to `sink` a band of rows at a
/// time as they are rasterised ([`DatasetWriter::add_streamed`] writes them
/// to disk): memory is the decoded map image, one band and the ground-truth
/// grids, never the map's class fractions.
///
/// [`DatasetWriter::add_streamed`]: crate::dataset::DatasetWriter::add_streamed
pub fn import_map_streamed(
    src: &MapSource,
    opts: &ImportOptions,
    sink: &mut dyn LayersSink,
) -> Result<SceneParts> {
    let set = &src.class_set;
    let mut pm = match set.encoding {
        crate::semantics::MapEncoding::Colour => load_colour_map(&src.map, set, opts.tolerance)?,
        crate::semantics::MapEncoding::Index { .. } => load_index_map(&src.map, set)?,
    };
    let mut files = vec![src.map.display().to_string()];
    if let Some(shades) = &src.shades {
        pm.add_overlay(set, SHADED_AREA, shades)?;
        files.push(shades.display().to_string());
    }
    let (width, height) = pm.raster_size(src.metres_per_pixel, opts.cell_m)?;
    sink.begin(set.len(), width, height)?;
    pm.rasterize_bands::<ImportError>(set, src.metres_per_pixel, opts.cell_m, |row, band| {
        Ok(sink.rows(row, band)?)
    })?;
    drop(pm);
    let spec = GridSpec {
        width,
        height,
        cell_m: opts.cell_m,
    };
    let priors = match &src.tracks {
        Some(t) => {
            files.push(t.path().display().to_string());
            Some(t.build_priors(&spec, &opts.priors)?)
        }
        None => None,
    };
    let reference = match (
        &src.reference,
        reference_px(opts.reference_px_per_cell, &spec),
    ) {
        (Some(p), px) if px > 0 => Some(grid_reference(
            &read_reference(p)?,
            src.metres_per_pixel,
            &spec,
            px,
        )),
        _ => None,
    };
    let track_count = priors.as_ref().map(|p| p.track_count);
    let (occupancy, dwell, stops, speed) = match priors {
        Some(p) => (
            Some(p.occupancy),
            Some(p.dwell),
            Some(p.stops),
            Some(p.speed),
        ),
        None => (None, None, None, None),
    };
    Ok(SceneParts {
        meta: SceneMeta {
            name: src.name.clone(),
            cell_m: opts.cell_m,
            width: spec.width,
            height: spec.height,
            track_count,
            class_set: set.clone(),
            provenance: Provenance {
                source: "map".into(),
                files,
                metres_per_pixel: Some(src.metres_per_pixel),
                notes: String::new(),
            },
        },
        occupancy,
        dwell,
        stops,
        speed,
        reference,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_images_are_capped_in_pixels() {
        let spec = |side: usize| GridSpec {
            width: side,
            height: side,
            cell_m: 0.4,
        };
        assert_eq!(reference_px(4, &spec(200)), 4);
        assert_eq!(reference_px(0, &spec(200)), 0);
        // 2000² cells: 2 pixels a side give 16 million pixels, 3 too many.
        assert_eq!(reference_px(4, &spec(2000)), 2);
        // 5000² cells: even one pixel per cell is over the cap.
        assert_eq!(reference_px(4, &spec(5000)), 0);
    }

    /// Streamed ground truth equals the ground truth of the whole track set,
    /// and an ungrouped file (rows of two tracks interleaved) gives the same
    /// grids through the fallback.
    #[test]
    fn streamed_ground_truth_equals_the_whole_read() {
        use std::io::Write;
        let spec = GridSpec {
            width: 12,
            height: 9,
            cell_m: 0.5,
        };
        let opts = PriorOptions::default();
        let mut rows = Vec::new();
        for id in 0..6u64 {
            for k in 0..40 {
                let t = k as f64 * 0.2;
                // Some walk, some linger (stops), one leaves the grid.
                let v = [0.8, 0.05, 1.4, 0.0, 2.0, 0.3][id as usize];
                let (x, y) = (0.3 + v * t, 0.4 + 0.6 * id as f64 + 0.01 * k as f64);
                rows.push((id, t, x, y));
            }
        }
        let write = |rows: &[(u64, f64, f64, f64)]| {
            let mut f = tempfile::NamedTempFile::new().unwrap();
            writeln!(f, "track_id,t_s,x_m,y_m").unwrap();
            for (id, t, x, y) in rows {
                writeln!(f, "{id},{t},{x},{y}").unwrap();
            }
            f
        };
        let grouped = write(&rows);
        let src = TrackSource::Csv(grouped.path().to_owned());
        let whole = build_priors(&src.read().unwrap(), &spec, &opts);
        assert!(whole.stops.sum() > 0.0 && whole.track_count == 6);
        assert_eq!(src.build_priors(&spec, &opts).unwrap(), whole);
        let mut interleaved = rows.clone();
        interleaved.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        let f = write(&interleaved);
        let src = TrackSource::Csv(f.path().to_owned());
        assert_eq!(src.build_priors(&spec, &opts).unwrap(), whole);
    }
}
