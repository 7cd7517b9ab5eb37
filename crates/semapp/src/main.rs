//! `semapp`: learn priors of human motion from semantic maps.

mod crops;
mod demo;
mod evaluate;
mod example;
mod export;
mod import;
mod inspect;
mod predict;
mod score;
mod simulate;
mod train;
mod weights;

use anyhow::Result;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use train::DeviceArg;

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
    Import(Box<import::ImportCommand>),
    /// Print a table of a dataset's scenes; optionally render them as PNGs.
    Inspect(inspect::InspectArgs),
    /// Sample training crops from a dataset (and optionally save them as .npy).
    Crops(crops::CropsArgs),
    /// Score a predicted grid against ground truth (KL, reverse KL, EMD).
    Score(score::ScoreArgs),
    /// Train semapp2, mae-semapp2 or semapp on a dataset.
    Train(train::TrainArgs),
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
        Command::Import(cmd) => import::run(*cmd),
        Command::Inspect(args) => inspect::run(args),
        Command::Crops(args) => crops::run(args),
        Command::Score(args) => score::run(args),
        Command::Train(args) => train::train(args),
        Command::Predict(args) => predict::predict(args),
        Command::Export(args) => export::run(args),
        Command::Weights(cmd) => weights::run(cmd),
        Command::Eval(cmd) => evaluate::run(cmd),
        Command::Example(args) => example::run(args),
        Command::Sim(args) => simulate::run(args),
        Command::Demo(args) => demo::run(args),
    }
}
