//! `semapp score`: a predicted grid against a scene's ground truth.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use semapp_core::dataset::{read_grid, read_npy, Scene, SceneMeta, Target};
use semapp_core::eval::uniform_walkable_prior;
use semapp_core::grid::Grid;
use semapp_core::metrics::{score, GroundDistance};

#[derive(Args)]
pub struct ScoreArgs {
    /// Dataset directory.
    pub dataset: PathBuf,
    /// Scene to score.
    #[arg(long)]
    pub scene: String,
    /// Predicted grid (.npy, [H, W] on the scene's cells).
    #[arg(long, required_unless_present = "uniform")]
    pub prediction: Option<PathBuf>,
    /// Score the uniform prior over walkable cells instead of a prediction.
    #[arg(long, conflicts_with = "prediction")]
    pub uniform: bool,
    /// Ground truth to compare with (occupancy, dwell or stops: distributions).
    #[arg(long, default_value = "occupancy")]
    pub target: Target,
    /// Spatial EMD with Euclidean ground distance (default Manhattan, exact).
    #[arg(long)]
    pub euclidean: bool,
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: ScoreArgs) -> Result<()> {
    if !args.target.is_distribution() {
        bail!(
            "{} is not a distribution; score occupancy, dwell or stops",
            args.target
        );
    }
    let dir = args.dataset.join(&args.scene);
    // A prediction needs the ground truth alone, not the class fractions
    // (which a city-sized map holds by the gigabyte).
    let (meta, truth, scene) = match &args.prediction {
        Some(_) => {
            let meta = SceneMeta::read(&dir)?;
            let truth = read_grid(&dir, args.target.name())?.with_context(|| {
                format!("scene {} has no {} ground truth", args.scene, args.target)
            })?;
            if (truth.width(), truth.height()) != (meta.width, meta.height) {
                bail!(
                    "scene {}: its {} grid is {} x {}, not the scene's {} x {}",
                    args.scene,
                    args.target,
                    truth.width(),
                    truth.height(),
                    meta.width,
                    meta.height
                );
            }
            (meta, truth, None)
        }
        None => {
            let scene = Scene::read(&dir)?;
            let truth = scene.target(args.target).cloned().with_context(|| {
                format!("scene {} has no {} ground truth", args.scene, args.target)
            })?;
            (scene.meta.clone(), truth, Some(scene))
        }
    };
    let prediction = match (&args.prediction, &scene) {
        (Some(p), _) => {
            let (shape, data) = read_npy(p)?;
            if shape != [truth.height(), truth.width()] {
                bail!(
                    "{}: shape {:?}, but the scene's grid is [{}, {}]",
                    p.display(),
                    shape,
                    truth.height(),
                    truth.width()
                );
            }
            Grid::from_vec(truth.width(), truth.height(), data)
                .context("prediction size mismatch")?
        }
        (None, Some(scene)) => uniform_walkable_prior(scene)?,
        (None, None) => unreachable!("the scene is read whenever there is no prediction"),
    };
    let ground = if args.euclidean {
        GroundDistance::Euclidean
    } else {
        GroundDistance::Manhattan
    };
    let s = score(&truth, &prediction, meta.cell_m, ground)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&s.to_json())?);
    } else {
        println!("{s}");
    }
    Ok(())
}
