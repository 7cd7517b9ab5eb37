//! `semapp sim`: synthetic cities with simulated pedestrians.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use semapp_core::dataset::SceneMeta;
use semapp_core::import::ImportOptions;
use semapp_core::sim::{
    import_simulation_into, write_simulation, PlaceWeights, SimConfig, SimManifest, SimScene,
};

#[derive(Args, Clone)]
#[command(
    after_help = "Each scene folder holds map.png (legend colours), map_shades.png (shaded \
    area as alpha), labelmap.txt and an SDD annotations.txt (30 fps rows, pixels of \
    estimated_scales.yaml's scale); sim.json records the settings. The same seed gives \
    byte-identical files.\n\nExamples:\n  semapp sim --out sim/cities --scenes 12 --import data/sim\n  \
    semapp sim --out sim/busy --rate 1.5 --destinations border=1,entrance=1,sitting=1"
)]
pub struct SimArgs {
    /// Output folder (an earlier simulation there is replaced; any other content is refused).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of scenes (city-000, city-001, ...).
    #[arg(long, default_value_t = 8)]
    pub scenes: usize,
    /// Seed; scene i depends only on the seed and its name.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Side of each (square) scene in metres.
    #[arg(long, default_value_t = 80.0)]
    pub size: f64,
    /// Height in metres, if not square.
    #[arg(long)]
    pub height: Option<f64>,
    /// Metres per pixel of each map image: 0.4 gives one pixel per 0.4 m
    /// cell, enough for a city-sized map (e.g. --size 2000) that would
    /// otherwise take 400 million pixels.
    #[arg(long, default_value_t = 0.1)]
    pub map_resolution: f64,
    /// Pedestrians arriving per second (0: the map alone, no tracks and no
    /// ground truth: a city to predict on, e.g. --size 2000 --map-resolution 0.4).
    #[arg(long, default_value_t = 0.5)]
    pub rate: f64,
    /// Recorded seconds per scene (after a 90 s warm-up that fills the scene).
    #[arg(long, default_value_t = 600.0)]
    pub duration: f64,
    /// Where trips start: relative weights of the map border and building entrances.
    #[arg(long, default_value = "border=0.55,entrance=0.45")]
    pub origins: String,
    /// Where trips go: border, entrance, sitting (a sitting area is a stop before a second destination).
    #[arg(long, default_value = "border=0.45,entrance=0.35,sitting=0.2")]
    pub destinations: String,
    /// Route temperature: 0 takes the cheapest route, higher values wander more.
    #[arg(long, default_value_t = 0.35)]
    pub temperature: f64,
    /// Also import the scenes into this dataset (default import settings).
    #[arg(long)]
    pub import: Option<PathBuf>,
    /// With --import: replace scenes of the same name already in that dataset.
    #[arg(long, requires = "import")]
    pub overwrite: bool,
}

fn weights(spec: &str, flag: &str) -> Result<PlaceWeights> {
    let mut w = PlaceWeights {
        border: 0.0,
        entrance: 0.0,
        sitting: 0.0,
    };
    for part in crate::train::list(spec) {
        let Some((k, v)) = part.split_once('=') else {
            bail!("{flag} {spec}: expected name=weight pairs such as border=0.5,entrance=0.5");
        };
        let v: f64 = v
            .trim()
            .parse()
            .with_context(|| format!("{flag}: weight \"{v}\" of {k} is not a number"))?;
        match k.trim() {
            "border" => w.border = v,
            "entrance" => w.entrance = v,
            "sitting" => w.sitting = v,
            other => bail!("{flag}: unknown place \"{other}\" (use border, entrance, sitting)"),
        }
    }
    Ok(w)
}

impl SimArgs {
    pub fn config(&self) -> Result<SimConfig> {
        let mut cfg = SimConfig {
            scenes: self.scenes,
            seed: self.seed,
            width_m: self.size,
            height_m: self.height.unwrap_or(self.size),
            map_m_per_px: self.map_resolution,
            ..SimConfig::default()
        };
        let b = &mut cfg.behaviour;
        b.arrival_rate = self.rate;
        b.duration_s = self.duration;
        b.origins = weights(&self.origins, "--origins")?;
        b.destinations = weights(&self.destinations, "--destinations")?;
        if !(self.temperature >= 0.0 && self.temperature.is_finite()) {
            bail!("--temperature must be >= 0, got {}", self.temperature);
        }
        b.temperature = self.temperature;
        if b.origins.sitting > 0.0 {
            bail!("--origins: sitting areas are stops, not origins (use border and entrance)");
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Simulates with a progress bar; returns the manifest.
pub fn simulate(cfg: &SimConfig, out: &Path) -> Result<SimManifest> {
    let bar = crate::progress_bar(cfg.scenes as u64, "simulating");
    let manifest = write_simulation(cfg, out, &|s: &SimScene| {
        bar.set_message(format!("{} ({} tracks)", s.name, s.tracks.len()));
        bar.inc(1);
    })
    .with_context(|| format!("simulating into {}", out.display()))?;
    bar.finish_and_clear();
    Ok(manifest)
}

/// Imports a simulation folder into a dataset, scene by scene with each
/// scene's semantics streamed to disk (replacing scenes of the same name if
/// `overwrite`); nothing moves into the dataset unless every scene imports.
pub fn import(
    dir: &Path,
    dataset: &Path,
    opts: &ImportOptions,
    overwrite: bool,
) -> Result<Vec<SceneMeta>> {
    crate::import::write_dataset_with(dataset, overwrite, |w| {
        import_simulation_into(dir, opts, w)
            .with_context(|| format!("importing the simulation in {}", dir.display()))
    })
}

pub fn run(args: SimArgs) -> Result<()> {
    let cfg = args.config()?;
    let start = std::time::Instant::now();
    let manifest = simulate(&cfg, &args.out)?;
    for s in &manifest.scenes {
        println!(
            "{:<10} {:>4}x{:<4} px  {:>4} tracks  {:>7} samples",
            s.name, s.width_px, s.height_px, s.tracks, s.samples
        );
    }
    println!(
        "simulated {} scene(s) of {}x{} m in {:.1} s -> {}",
        manifest.scenes.len(),
        cfg.width_m,
        cfg.height_m,
        start.elapsed().as_secs_f64(),
        args.out.display()
    );
    if let Some(ds) = &args.import {
        let n = import(&args.out, ds, &ImportOptions::default(), args.overwrite)?.len();
        println!("imported {n} scene(s) into {}", ds.display());
    }
    Ok(())
}
