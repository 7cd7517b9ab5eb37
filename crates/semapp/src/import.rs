//! `semapp import`: maps and trajectories into a dataset directory.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};

use semapp_core::dataset::{DatasetWriter, Scene};
use semapp_core::import::{
    import_map_streamed, import_sdd, import_semapp2, ImportOptions, MapSource, TrackSource,
};
use semapp_core::priors::{BoxSmoothing, PriorOptions, PriorSmoothing};
use semapp_core::semantics::{ClassSet, ColourTolerance};

#[derive(Subcommand)]
pub enum ImportCommand {
    /// The semapp2 authors' maps: a class-set folder such as `maps/12semantics`
    /// (13 classes) or `maps/semantics` (9 classes) with `labelmap.txt` and one
    /// `stanford_<x>/` folder per map.
    #[command(
        after_help = "Example:\n  semapp import semapp2 sdd-semapp2/maps/12semantics \
        --scales sdd-semapp2/scales.csv --out data/sdd13"
    )]
    Semapp2 {
        /// Class-set folder holding labelmap.txt and the map folders.
        maps_dir: PathBuf,
        /// scales.csv with metres per pixel of each map and per cell of its grids.
        #[arg(long)]
        scales: PathBuf,
        #[command(flatten)]
        common: CommonImport,
    },
    /// Raw SDD annotations (OpenTraj layout: <scene>/video<n>/annotations.txt and
    /// estimated_scales.yaml) with Y-Net's 5-class masks (<scene>_<n>_mask.png);
    /// ground truth is built from the trajectories.
    #[command(
        after_help = "Example:\n  semapp import sdd sdd-opentraj/SDD --masks sdd-ynet-masks --out data/sdd5"
    )]
    Sdd {
        sdd_dir: PathBuf,
        #[arg(long)]
        masks: PathBuf,
        /// Agent labels to keep (comma-separated; "all" keeps every agent).
        #[arg(long, default_value = "Pedestrian")]
        labels: String,
        #[command(flatten)]
        common: CommonImport,
    },
    /// A folder written by `semapp sim` (its sim.json lists the scenes).
    #[command(after_help = "Example:\n  semapp import sim sim/cities --out data/sim")]
    Sim {
        sim_dir: PathBuf,
        #[command(flatten)]
        common: CommonImport,
    },
    /// One map given file by file, with optional trajectories.
    #[command(
        after_help = "Example:\n  semapp import map --map plaza.png --classes sdd13 \
        --metres-per-pixel 0.05 --tracks plaza.csv --name plaza --out data/mine"
    )]
    Map {
        /// Colour PNG (legend colours) or index PNG (for index class sets such as ynet5).
        #[arg(long)]
        map: PathBuf,
        /// sdd13, sdd9, ynet5, or a CVAT labelmap.txt.
        #[arg(long, default_value = "sdd13")]
        classes: String,
        /// Metres per pixel of the map image.
        #[arg(long)]
        metres_per_pixel: f64,
        /// Scene name (letters, digits, '-', '_', '.').
        #[arg(long)]
        name: String,
        /// Overlay PNG of the "shaded area" class (alpha = coverage).
        #[arg(long)]
        shades: Option<PathBuf>,
        /// Trajectories as CSV `track_id,t_s,x_m,y_m` (metres in the map frame).
        #[arg(long, conflicts_with = "sdd_annotations")]
        tracks: Option<PathBuf>,
        /// Trajectories as an SDD annotations.txt.
        #[arg(long)]
        sdd_annotations: Option<PathBuf>,
        /// Metres per pixel of the SDD annotations (default: the map's).
        #[arg(long, requires = "sdd_annotations")]
        sdd_metres_per_pixel: Option<f64>,
        /// Agent labels to keep from SDD annotations.
        #[arg(long, default_value = "Pedestrian")]
        labels: String,
        /// Reference image (a video frame of the same extent as the map).
        #[arg(long)]
        reference: Option<PathBuf>,
        #[command(flatten)]
        common: CommonImport,
    },
}

/// Options shared by every importer.
#[derive(Args, Clone)]
pub struct CommonImport {
    /// Dataset directory to write (created if needed).
    #[arg(long)]
    out: PathBuf,
    /// Replace scenes of the same name already in --out (otherwise the import
    /// refuses and writes nothing).
    #[arg(long)]
    overwrite: bool,
    /// Cell size in metres.
    #[arg(long, default_value_t = 0.4)]
    cell_m: f64,
    /// Largest RGB distance of a map pixel from the nearest blend of two legend colours.
    #[arg(long, default_value_t = 40.0)]
    colour_tolerance: f32,
    /// Snap pixels beyond the tolerance to the nearest class instead of failing.
    #[arg(long)]
    lenient: bool,
    /// Store the ground truth unsmoothed (same as --box-passes 0).
    #[arg(long)]
    no_smoothing: bool,
    /// Box filter side (cells) smoothing occupancy, dwell and speed (the paper: 4).
    #[arg(long, default_value_t = 4)]
    r#box: usize,
    /// Box filter side (cells) smoothing stops (the paper: 8).
    #[arg(long, default_value_t = 8)]
    stops_box: usize,
    /// How many times each box filter is applied (the paper: 2).
    #[arg(long, default_value_t = 2)]
    box_passes: usize,
    /// Samples further apart than this (s) are not joined into a path segment.
    #[arg(long, default_value_t = 1.0)]
    max_gap_s: f64,
    /// Speed (m/s) below which a pedestrian stands still.
    #[arg(long, default_value_t = 0.2)]
    stop_speed: f64,
    /// Minimum standing time (s) that counts as a stop.
    #[arg(long, default_value_t = 2.0)]
    stop_min_s: f64,
    /// Pixels per cell of the stored reference image (0: none).
    #[arg(long, default_value_t = 4)]
    reference_px: u32,
}

impl CommonImport {
    fn options(&self) -> Result<ImportOptions> {
        if !(self.cell_m > 0.0 && self.cell_m.is_finite()) {
            bail!(
                "--cell-m must be a positive number of metres, got {}",
                self.cell_m
            );
        }
        for (name, v) in [
            ("--max-gap-s", self.max_gap_s),
            ("--stop-speed", self.stop_speed),
            ("--stop-min-s", self.stop_min_s),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                bail!("{name} must be a non-negative number, got {v}");
            }
        }
        Ok(ImportOptions {
            cell_m: self.cell_m,
            tolerance: ColourTolerance {
                max_distance: self.colour_tolerance,
                lenient: self.lenient,
            },
            priors: PriorOptions {
                max_gap_s: self.max_gap_s,
                stop_speed_mps: self.stop_speed,
                stop_min_s: self.stop_min_s,
                smoothing: if self.no_smoothing {
                    PriorSmoothing::NONE
                } else {
                    let b = |size| BoxSmoothing {
                        size,
                        passes: self.box_passes,
                    };
                    PriorSmoothing {
                        occupancy: b(self.r#box),
                        stops: b(self.stops_box),
                        speed: b(self.r#box),
                    }
                },
                ..PriorOptions::default()
            },
            reference_px_per_cell: self.reference_px,
        })
    }
}

fn labels(spec: &str) -> Vec<String> {
    if spec.eq_ignore_ascii_case("all") {
        return Vec::new();
    }
    crate::train::list(spec)
}

/// Runs an importer with a progress bar advanced once per finished scene.
fn with_import_bar<T>(run: impl FnOnce(&(dyn Fn(&str, usize) + Sync)) -> T) -> T {
    let bar = crate::progress_bar(0, "importing");
    let result = run(&|name, total| {
        bar.set_length(total as u64);
        bar.set_message(name.to_owned());
        bar.inc(1);
    });
    bar.finish_and_clear();
    result
}

/// Stages scenes and commits them all at once, so that an error leaves no
/// partial dataset; existing scenes of the same name are replaced only if `overwrite`.
pub(crate) fn write_dataset(out: &Path, scenes: &[Scene], overwrite: bool) -> Result<()> {
    write_dataset_with(out, overwrite, |w| {
        for s in scenes {
            w.add(s)
                .with_context(|| format!("cannot write scene {}", s.meta.name))?;
        }
        Ok(())
    })
}

/// [`write_dataset`] for scenes that `stage` writes into the writer itself
/// (streamed semantics); the commit happens only if it succeeds.
pub(crate) fn write_dataset_with<T>(
    out: &Path,
    overwrite: bool,
    stage: impl FnOnce(&mut DatasetWriter) -> Result<T>,
) -> Result<T> {
    let mut w = DatasetWriter::create(out)
        .with_context(|| format!("cannot create dataset {}", out.display()))?
        .overwrite(overwrite);
    let staged = stage(&mut w)?;
    w.commit()
        .with_context(|| format!("cannot move scenes into {}", out.display()))?;
    Ok(staged)
}

pub fn run(cmd: ImportCommand) -> Result<()> {
    let (scenes, out, overwrite) = match cmd {
        ImportCommand::Semapp2 {
            maps_dir,
            scales,
            common,
        } => {
            let opts = common.options()?;
            let scenes =
                with_import_bar(|progress| import_semapp2(&maps_dir, &scales, &opts, progress))
                    .with_context(|| {
                        format!("importing semapp2 maps from {}", maps_dir.display())
                    })?;
            (scenes, common.out, common.overwrite)
        }
        ImportCommand::Sdd {
            sdd_dir,
            masks,
            labels: l,
            common,
        } => {
            let opts = common.options()?;
            let scenes = with_import_bar(|progress| {
                import_sdd(&sdd_dir, &masks, &labels(&l), &opts, progress)
            })
            .with_context(|| format!("importing SDD from {}", sdd_dir.display()))?;
            (scenes, common.out, common.overwrite)
        }
        ImportCommand::Sim { sim_dir, common } => {
            let opts = common.options()?;
            let metas = crate::simulate::import(&sim_dir, &common.out, &opts, common.overwrite)?;
            let with_gt = metas.iter().filter(|m| m.track_count.is_some()).count();
            return report_written(metas.len(), with_gt, &common.out);
        }
        ImportCommand::Map {
            map,
            classes,
            metres_per_pixel,
            name,
            shades,
            tracks,
            sdd_annotations,
            sdd_metres_per_pixel,
            labels: l,
            reference,
            common,
        } => {
            let opts = common.options()?;
            if !(metres_per_pixel > 0.0 && metres_per_pixel.is_finite()) {
                bail!("--metres-per-pixel must be positive, got {metres_per_pixel}");
            }
            let class_set = ClassSet::resolve(&classes)?;
            let tracks = match (tracks, sdd_annotations) {
                (Some(csv), _) => Some(TrackSource::Csv(csv)),
                (None, Some(path)) => Some(TrackSource::Sdd {
                    path,
                    metres_per_pixel: sdd_metres_per_pixel.unwrap_or(metres_per_pixel),
                    labels: labels(&l),
                }),
                (None, None) => None,
            };
            let src = MapSource {
                name,
                map,
                class_set,
                metres_per_pixel,
                shades,
                tracks,
                reference,
            };
            // The map's semantics go to disk band by band: a city-sized
            // map never holds its class fractions in memory.
            let parts = write_dataset_with(&common.out, common.overwrite, |w| {
                w.add_streamed(&src.name, |sink| import_map_streamed(&src, &opts, sink))
                    .with_context(|| format!("importing map {}", src.map.display()))
            })?;
            let with_gt = parts.occupancy.is_some() as usize;
            return report_written(1, with_gt, &common.out);
        }
    };
    write_dataset(&out, &scenes, overwrite)?;
    let with_gt = scenes.iter().filter(|s| s.has_ground_truth()).count();
    report_written(scenes.len(), with_gt, &out)
}

fn report_written(scenes: usize, with_ground_truth: usize, out: &Path) -> Result<()> {
    println!(
        "wrote {scenes} scene(s) ({with_ground_truth} with ground truth) to {}",
        out.display()
    );
    Ok(())
}
