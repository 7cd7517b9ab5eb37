//! `semapp example`: the whole data path on the built-in example scene
//! (`examples/tiny/`, embedded in the binary so it runs from anywhere).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use semapp_core::crops::{training_crops, CropSampler, Symmetry};
use semapp_core::dataset::{Scene, Target};
use semapp_core::eval::uniform_walkable_prior;
use semapp_core::import::{import_map, ImportOptions, MapSource, TrackSource};
use semapp_core::metrics::{score, GroundDistance};
use semapp_core::rendering::render_scene;
use semapp_core::semantics::{ClassSet, LabelMap};

const FILES: [(&str, &[u8]); 4] = [
    (
        "tiny_colors.png",
        include_bytes!("../../../examples/tiny/tiny_colors.png"),
    ),
    (
        "tiny_shades.png",
        include_bytes!("../../../examples/tiny/tiny_shades.png"),
    ),
    (
        "labelmap.txt",
        include_bytes!("../../../examples/tiny/labelmap.txt"),
    ),
    (
        "tracks.csv",
        include_bytes!("../../../examples/tiny/tracks.csv"),
    ),
];

/// Metres per pixel of the example map (see examples/tiny/make_example.py).
const EXAMPLE_M_PER_PX: f64 = 0.1;

#[derive(Args)]
pub struct ExampleArgs {
    /// Output directory (input files, dataset, renders, crops).
    #[arg(long, default_value = "semapp-example")]
    pub out: PathBuf,
}

pub fn run(args: ExampleArgs) -> Result<()> {
    let input = args.out.join("input");
    std::fs::create_dir_all(&input).with_context(|| format!("creating {}", input.display()))?;
    for (name, bytes) in FILES {
        let p = input.join(name);
        std::fs::write(&p, bytes).with_context(|| format!("writing {}", p.display()))?;
    }
    let labelmap = LabelMap::read(&input.join("labelmap.txt"))?;
    let src = MapSource {
        name: "tiny-courtyard".into(),
        map: input.join("tiny_colors.png"),
        class_set: ClassSet::from_labelmap("sdd13", &labelmap, &["shaded area"]),
        metres_per_pixel: EXAMPLE_M_PER_PX,
        shades: Some(input.join("tiny_shades.png")),
        tracks: Some(TrackSource::Csv(input.join("tracks.csv"))),
        reference: None,
    };
    let opts = ImportOptions::default();
    println!("1/4 import: semantic map + tracks.csv -> dataset");
    let scene = import_map(&src, &opts)?;
    let dataset = args.out.join("dataset");
    // The example's dataset is its own output: a rerun replaces it.
    crate::import::write_dataset(&dataset, std::slice::from_ref(&scene), true)?;
    let scene = Scene::read(&dataset.join(&scene.meta.name))?;
    let m = &scene.meta;
    println!(
        "    {}: {}x{} cells of {} m ({:.0}x{:.0} m), {} channels, {} tracks -> {}",
        m.name,
        m.width,
        m.height,
        m.cell_m,
        m.width as f64 * m.cell_m,
        m.height as f64 * m.cell_m,
        m.class_set.len(),
        m.track_count.unwrap_or(0),
        dataset.display()
    );
    let render = args.out.join("render");
    let files = render_scene(&scene, &render, 6)?;
    println!("2/4 render: {} PNGs in {}", files.len(), render.display());
    let sampler = CropSampler {
        size: 32,
        per_scene: 50,
        min_mass: 0.0,
        seed: 0,
    };
    let crops = training_crops(&scene, &sampler, &[Target::Occupancy], &Symmetry::PAPER)?;
    let crops_dir = args.out.join("crops");
    std::fs::create_dir_all(&crops_dir)?;
    crate::crops::save_crops(&crops_dir, &m.name, &crops)?;
    println!(
        "3/4 crops: {} windows of {}x{} cells x {} symmetries = {} samples in {}",
        sampler.per_scene,
        sampler.size,
        sampler.size,
        Symmetry::PAPER.len(),
        crops.len(),
        crops_dir.display()
    );
    let truth = scene
        .occupancy
        .as_ref()
        .context("example scene has no occupancy")?;
    let uniform = uniform_walkable_prior(&scene)?;
    let s = score(truth, &uniform, m.cell_m, GroundDistance::Manhattan)?;
    println!("4/4 score: uniform prior over walkable cells vs ground-truth occupancy");
    for line in s.to_string().lines() {
        println!("    {line}");
    }
    println!("done: everything is under {}", args.out.display());
    Ok(())
}
