//! `semapp crops`: training samples cut from a dataset.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use semapp_core::crops::{training_crops, CropSampler};
use std::path::Path;

use semapp_core::crops::Crop;
use semapp_core::dataset::{list_scenes, write_npy, Scene, Target};

#[derive(Args)]
pub struct CropsArgs {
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
    #[arg(long, default_value = "paper", value_parser = crate::train::symmetry_list)]
    symmetries: crate::train::SymmetryList,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write `<scene>_inputs.npy` [N,C,S,S] and `<scene>_targets.npy` [N,1,S,S] here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(args: CropsArgs) -> Result<()> {
    let symmetries = args.symmetries.0;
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
            save_crops(out, &name, &crops)?;
        }
    }
    println!("{total} crops in all");
    Ok(())
}

/// Writes `<scene>_inputs.npy` [N, C, S, S] and `<scene>_targets.npy` [N, T, S, S].
pub fn save_crops(out: &Path, scene: &str, crops: &[Crop]) -> Result<()> {
    let Some(first) = crops.first() else {
        return Ok(());
    };
    let (c, t, s) = (
        first.input.channels(),
        first.target.channels(),
        first.input.width(),
    );
    let mut inputs = Vec::with_capacity(crops.len() * c * s * s);
    let mut targets = Vec::with_capacity(crops.len() * t * s * s);
    for crop in crops {
        inputs.extend_from_slice(crop.input.data());
        targets.extend_from_slice(crop.target.data());
    }
    let n = crops.len() as u64;
    write_npy(
        &out.join(format!("{scene}_inputs.npy")),
        &[n, c as u64, s as u64, s as u64],
        &inputs,
    )?;
    write_npy(
        &out.join(format!("{scene}_targets.npy")),
        &[n, t as u64, s as u64, s as u64],
        &targets,
    )?;
    Ok(())
}
