//! Using the library: load a trained run, predict a whole scene, score it.
//!
//!     cargo run --release -p semapp-core --example predict_scene -- RUN DATASET SCENE
//!
//! `RUN` is a directory made by `semapp train`, `DATASET` one made by
//! `semapp import` and `SCENE` a scene in it. Prints each target's KL and
//! spatial EMD against the scene's ground truth (when it has one) and
//! writes nothing. `semapp predict` does the same with pictures and files.

use std::path::PathBuf;
use std::process::ExitCode;

use semapp_core::dataset::Scene;
use semapp_core::metrics::{score, GroundDistance};
use semapp_core::models::Device;
use semapp_core::predict::Predictor;

fn run(run: PathBuf, dataset: PathBuf, scene: &str) -> Result<(), Box<dyn std::error::Error>> {
    let predictor = Predictor::load(&run, false, Device::flex())?;
    let scene = Scene::read(&dataset.join(scene))?;
    // Windows of the crop size the model was trained on, overlapping by
    // three quarters; maps smaller than a window are zero-padded.
    let windows = predictor.scene_windows(&scene, (predictor.crop_size / 4).max(1))?;
    let (grids, coverage) = predictor.predict_scene(&scene, &windows, 32)?;
    println!(
        "{}: {} windows, coverage {:.1}%",
        scene.meta.name,
        windows.len(),
        coverage * 100.0
    );
    for (target, grid) in predictor.spec.targets.iter().zip(&grids) {
        match scene.target(*target) {
            Some(truth) if target.is_distribution() => {
                let s = score(truth, grid, scene.meta.cell_m, GroundDistance::Manhattan)?;
                println!(
                    "  {target}: KL(P‖Q) {:.4}, spatial EMD {:.2} m",
                    s.kl, s.spatial_emd.metres
                );
            }
            _ => println!("  {target}: predicted (no ground truth to score it against)"),
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run_dir, dataset, scene] = args.as_slice() else {
        eprintln!("usage: predict_scene RUN DATASET SCENE");
        return ExitCode::from(2);
    };
    match run(run_dir.into(), dataset.into(), scene) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
