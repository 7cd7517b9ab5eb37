//! `semapp inspect`: a table of a dataset's scenes, and their pictures.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use semapp_core::dataset::{list_scenes, Scene};
use semapp_core::rendering::render_scene;

#[derive(Args)]
pub struct InspectArgs {
    /// Dataset directory (or a single scene directory).
    pub dataset: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Render each scene's semantic map and ground-truth heat maps as PNGs here.
    #[arg(long)]
    pub render: Option<PathBuf>,
    /// Pixels per cell of the rendered PNGs.
    #[arg(long, default_value_t = 4)]
    pub px_per_cell: u32,
}

/// A scene directory itself, or every scene of a dataset directory.
fn scene_dirs(path: &Path) -> Result<Vec<PathBuf>> {
    if path.join("scene.toml").is_file() {
        return Ok(vec![path.to_owned()]);
    }
    Ok(list_scenes(path)?
        .into_iter()
        .map(|n| path.join(n))
        .collect())
}

pub fn run(args: InspectArgs) -> Result<()> {
    let dirs = scene_dirs(&args.dataset)?;
    let mut rows = Vec::new();
    if !args.json {
        println!(
            "{:<22} {:>9} {:>13} {:>6} {:>6}  {:<21} largest classes",
            "scene", "cells", "metres", "cell", "tracks", "ground truth"
        );
    }
    for dir in dirs {
        let scene = Scene::read(&dir)?;
        let m = &scene.meta;
        let n = (m.width * m.height) as f64;
        let fractions: Vec<(String, f64)> = m
            .class_set
            .channels
            .iter()
            .enumerate()
            .map(|(c, ch)| {
                let s: f64 = scene.semantics.channel(c).iter().map(|&v| v as f64).sum();
                (ch.name.clone(), s / n)
            })
            .collect();
        let gt: Vec<&str> = scene
            .grids()
            .iter()
            .filter(|(_, g)| g.is_some())
            .map(|(name, _)| *name)
            .collect();
        if args.json {
            rows.push(json!({
                "name": m.name,
                "width": m.width,
                "height": m.height,
                "cell_m": m.cell_m,
                "width_m": m.width as f64 * m.cell_m,
                "height_m": m.height as f64 * m.cell_m,
                "class_set": m.class_set.name,
                "class_fractions": fractions.iter().map(|(k, v)| (k.clone(), json!(v))).collect::<serde_json::Map<_, _>>(),
                "track_count": m.track_count,
                "ground_truth": gt,
                "reference": scene.reference.is_some(),
                "source": m.provenance.source,
            }));
        } else {
            let mut top = fractions.clone();
            top.sort_by(|a, b| b.1.total_cmp(&a.1));
            let top: Vec<String> = top
                .iter()
                .take(3)
                .filter(|(_, f)| *f > 0.0)
                .map(|(k, f)| format!("{k} {:.0}%", 100.0 * f))
                .collect();
            println!(
                "{:<22} {:>9} {:>13} {:>6} {:>6}  {:<21} {}",
                m.name,
                format!("{}x{}", m.width, m.height),
                format!(
                    "{:.1}x{:.1}",
                    m.width as f64 * m.cell_m,
                    m.height as f64 * m.cell_m
                ),
                format!("{}m", m.cell_m),
                m.track_count.map_or("-".to_string(), |t| t.to_string()),
                if gt.is_empty() {
                    "none".to_string()
                } else {
                    gt.join(",")
                },
                top.join(", ")
            );
        }
        if let Some(dir) = &args.render {
            render_scene(&scene, dir, args.px_per_cell)
                .with_context(|| format!("rendering {}", m.name))?;
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    if let Some(dir) = &args.render {
        eprintln!("rendered PNGs in {}", dir.display());
    }
    Ok(())
}
