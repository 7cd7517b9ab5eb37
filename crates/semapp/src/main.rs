//! `semapp`: learn priors of human motion from semantic maps.

mod demo;
mod evaluate;
mod example;
mod export;
mod inspect;
mod learn;
mod predict;
mod simulate;
mod weights;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use semapp_core::crops::{training_crops, CropSampler, Symmetry};
use semapp_core::dataset::{list_scenes, DatasetWriter, Scene, Target};
use semapp_core::import::{
    import_map, import_sdd, import_semapp2, ImportOptions, MapSource, TrackSource,
};
use semapp_core::priors::{BoxSmoothing, PriorOptions, PriorSmoothing};
use semapp_core::semantics::{ClassSet, ColourTolerance};

use learn::DeviceArg;

#[derive(Parser)]
#[command(
    name = "semapp",
    version,
    about = "Priors of human motion (occupancy, stops, speed) from semantic maps",
    long_about = "Priors of human motion (where people walk, stop, and how fast) from semantic maps.\n\n\
        Typical flow: `semapp import ...` turns maps and trajectories into a dataset \
        (one directory per scene, NumPy .npy grids at ~0.4 m per cell), `semapp inspect` \
        shows and renders it, `semapp crops` cuts training samples, `semapp score` compares \
        a prediction with the ground truth, `semapp train` / `predict` / `eval` learn and compare \
        models, `semapp sim` makes synthetic cities. `semapp demo` runs all of it on built-in \
        synthetic cities; `semapp example` the data path on one hand-made scene."
)]
struct Cli {
    /// Where the networks run: flex (CPU), wgpu or cuda (builds with those
    /// features, see the README), or auto (the best this build has).
    #[arg(long, global = true, value_enum, default_value_t = DeviceArg::Flex)]
    device: DeviceArg,
    /// Worker threads of the CPU kernels (default: one per logical CPU, or
    /// RAYON_NUM_THREADS).
    #[arg(long, global = true, value_parser = clap::value_parser!(u16).range(1..))]
    threads: Option<u16>,
    #[command(subcommand)]
    command: Command,
}

/// `--device`, given once for the whole command line.
static DEVICE: std::sync::OnceLock<DeviceArg> = std::sync::OnceLock::new();

/// The device `--device` names.
pub(crate) fn device() -> Result<semapp_core::models::Device> {
    DEVICE.get().copied().unwrap_or(DeviceArg::Flex).device()
}

#[derive(Subcommand)]
enum Command {
    /// Import maps and trajectories into a dataset directory.
    #[command(subcommand)]
    Import(Box<ImportCommand>),
    /// Print a table of a dataset's scenes; optionally render them as PNGs.
    Inspect(inspect::InspectArgs),
    /// Sample training crops from a dataset (and optionally save them as .npy).
    Crops(CropsArgs),
    /// Score a predicted grid against ground truth (KL, reverse KL, EMD).
    Score(inspect::ScoreArgs),
    /// Train semapp2, mae-semapp2 or semapp on a dataset.
    Train(learn::TrainArgs),
    /// Predict whole-map priors with a trained model (and score them if the scene has ground truth).
    Predict(predict::PredictArgs),
    /// Write a grid (ground truth or prediction) for robots: nav2 maps, nav2 filter masks, a ROS bag.
    Export(export::ExportArgs),
    /// A run's weights to and from safetensors files for PyTorch.
    #[command(subcommand)]
    Weights(weights::WeightsCommand),
    /// Evaluate methods: leave-one-map-out cross-validation with baselines and reports.
    #[command(subcommand)]
    Eval(evaluate::EvalCommand),
    /// Run the whole data path on the built-in example scene.
    Example(example::ExampleArgs),
    /// Generate synthetic cities with simulated pedestrians (maps + SDD annotations).
    Sim(simulate::SimArgs),
    /// Simulate cities, cross-validate semapp2, semapp and the baselines, write the report.
    Demo(demo::DemoArgs),
}

#[derive(Subcommand)]
enum ImportCommand {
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
struct CommonImport {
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

#[derive(Args)]
struct CropsArgs {
    /// Dataset directory.
    dataset: PathBuf,
    /// Ground truth the crops must have mass of.
    #[arg(long, default_value = "occupancy")]
    target: Target,
    /// Crop side in cells.
    #[arg(long, default_value_t = 64)]
    size: usize,
    /// Windows per scene (each gives one crop per symmetry).
    #[arg(long, default_value_t = 300)]
    per_scene: usize,
    /// Symmetries: "paper" (identity, 3 rotations, 2 flips), "all" (the 8 of the square),
    /// "none", or a list such as "id,rot90,fliph".
    #[arg(long, default_value = "paper")]
    symmetries: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write `<scene>_inputs.npy` [N,C,S,S] and `<scene>_targets.npy` [N,1,S,S] here.
    #[arg(long)]
    out: Option<PathBuf>,
}

fn labels(spec: &str) -> Vec<String> {
    if spec.eq_ignore_ascii_case("all") {
        return Vec::new();
    }
    learn::list(spec)
}

pub(crate) fn progress_bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} {msg} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix(what.to_owned());
    bar
}

/// Runs an importer with a progress bar advanced once per finished scene.
fn with_import_bar<T>(run: impl FnOnce(&(dyn Fn(&str, usize) + Sync)) -> T) -> T {
    let bar = progress_bar(0, "importing");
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
    let mut w = DatasetWriter::create(out)
        .with_context(|| format!("cannot create dataset {}", out.display()))?
        .overwrite(overwrite);
    for s in scenes {
        w.add(s)
            .with_context(|| format!("cannot write scene {}", s.meta.name))?;
    }
    w.commit()
        .with_context(|| format!("cannot move scenes into {}", out.display()))?;
    Ok(())
}

fn run_import(cmd: ImportCommand) -> Result<()> {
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
            let scenes = simulate::import_scenes(&sim_dir, &common.options()?)?;
            (scenes, common.out, common.overwrite)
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
            let scene = import_map(&src, &opts)
                .with_context(|| format!("importing map {}", src.map.display()))?;
            (vec![scene], common.out, common.overwrite)
        }
    };
    write_dataset(&out, &scenes, overwrite)?;
    let with_gt = scenes.iter().filter(|s| s.has_ground_truth()).count();
    println!(
        "wrote {} scene(s) ({} with ground truth) to {}",
        scenes.len(),
        with_gt,
        out.display()
    );
    Ok(())
}

fn run_crops(args: CropsArgs) -> Result<()> {
    let symmetries = Symmetry::parse_list(&args.symmetries)?;
    let sampler = CropSampler {
        size: args.size,
        per_scene: args.per_scene,
        min_mass: 0.0,
        seed: args.seed,
    };
    let names = list_scenes(&args.dataset)?;
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    }
    let mut total = 0usize;
    for name in names {
        let scene = Scene::read(&args.dataset.join(&name))?;
        if scene.target(args.target).is_none() {
            println!("{name:<24} skipped: no {} ground truth", args.target);
            continue;
        }
        let crops = match training_crops(&scene, &sampler, &[args.target], &symmetries) {
            Ok(c) => c,
            Err(e) => {
                println!("{name:<24} skipped: {e}");
                continue;
            }
        };
        println!("{name:<24} {} crops", crops.len());
        total += crops.len();
        if let Some(out) = &args.out {
            inspect::save_crops(out, &name, &crops)?;
        }
    }
    println!("{total} crops in all");
    Ok(())
}

fn main() -> Result<()> {
    // Before any thread allocates: reuse freed tensor buffers instead of
    // mapping fresh pages for each (docs/performance.md).
    semapp_core::runtime::keep_freed_memory();
    let cli = Cli::parse();
    // The main thread works in the thread pool that the kernels split
    // their work over, instead of waiting on it (docs/performance.md).
    semapp_core::runtime::join_thread_pool(cli.threads.map(usize::from));
    let _ = DEVICE.set(cli.device);
    match cli.command {
        Command::Import(cmd) => run_import(*cmd),
        Command::Inspect(args) => inspect::run(args),
        Command::Crops(args) => run_crops(args),
        Command::Score(args) => inspect::run_score(args),
        Command::Train(args) => learn::train(args),
        Command::Predict(args) => predict::predict(args),
        Command::Export(args) => export::run(args),
        Command::Weights(cmd) => weights::run(cmd),
        Command::Eval(cmd) => evaluate::run(cmd),
        Command::Example(args) => example::run(args),
        Command::Sim(args) => simulate::run(args),
        Command::Demo(args) => demo::run(args),
    }
}
