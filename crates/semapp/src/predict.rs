//! `semapp predict`: whole-map priors from a trained run, in memory or, for
//! maps of any size, in strips streamed to disk.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;

use semapp_core::crops::{random_windows, Symmetry};
use semapp_core::dataset::{write_npy, NpyRows, Scene, SceneMeta, SemanticRows};
use semapp_core::grid::Grid;
use semapp_core::import::{import_map, ImportOptions, MapSource};
use semapp_core::metrics::{score, GroundDistance};
use semapp_core::predict::{Predictor, Stitching, TiledOptions};
use semapp_core::rendering::{render_comparison, render_heatmap};
use semapp_core::semantics::ClassSet;

use crate::train::{at_least_one, save_png};

#[derive(Args)]
#[command(
    after_help = "Examples:\n  semapp predict --run runs/coupa3 --data data/sdd13 --scene stanford_coupa3 --out pred/\n  \
    semapp predict --run runs/coupa3 --map plaza.png --classes sdd13 --metres-per-pixel 0.05 --out pred/\n  \
    semapp predict --run runs/coupa3 --data data/city --scene city-000 --tiled --out pred/\n\n\
    A map of more than 2^22 (4.2 million) cells, e.g. 2500 x 2500, is predicted in strips of rows (--tiled):\n\
    memory is one strip, not the map; only the .npy grids are written (score them with `semapp score`)."
)]
pub struct PredictArgs {
    /// Run directory of a trained model.
    #[arg(long)]
    pub run: PathBuf,
    /// Dataset holding the scene to predict.
    #[arg(long, requires = "scene", conflicts_with = "map")]
    pub data: Option<PathBuf>,
    #[arg(long)]
    pub scene: Option<String>,
    /// A bare map instead: colour or index PNG.
    #[arg(long, requires = "metres_per_pixel")]
    pub map: Option<PathBuf>,
    #[arg(long, default_value = "sdd13")]
    pub classes: String,
    #[arg(long)]
    pub metres_per_pixel: Option<f64>,
    #[arg(long)]
    pub shades: Option<PathBuf>,
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Output directory (.npy grids and PNGs).
    #[arg(long)]
    pub out: PathBuf,
    /// Sliding-window stride in cells (default: a quarter of the crop; at
    /// most the crop).
    #[arg(long, value_parser = at_least_one)]
    pub stride: Option<usize>,
    /// The paper's placement instead: this many random crops (it used 200).
    #[arg(long, value_parser = at_least_one)]
    pub random_crops: Option<usize>,
    /// Test-time augmentation: predict every window under the 8 rotations
    /// and mirrorings of the square, and average (8x the work; a little
    /// closer to the truth on SDD, see docs/results/sdd13-context).
    #[arg(long)]
    pub tta: bool,
    /// Weight overlapping windows towards their centres, where they see
    /// the most context, instead of equally.
    #[arg(long)]
    pub taper: bool,
    /// Scale a run's correction to its prior by this factor before the
    /// prior is added: 1 is the network as trained, 0 its prior alone,
    /// between them the correction shrunk towards the prior (`eval crossval`'s
    /// `@shrink` chooses it on validation maps), or `auto`: the weight
    /// `semapp train` chose on the run's validation maps. Runs with a
    /// prior only.
    #[arg(long, default_value = "1", value_parser = correction_weight, allow_negative_numbers = true)]
    pub correction_weight: CorrectionWeight,
    /// Mix the predicted distribution with the run's prior: `(1 - A)`
    /// network + `A` prior, a share between 0 (the network alone) and 1
    /// (its prior). Hedges against cells the network rules out where
    /// people do walk (`eval crossval`'s `@mix` chooses it on validation
    /// maps). Runs with a prior only.
    #[arg(long, default_value_t = 0.0, value_parser = prior_mix)]
    pub prior_mix: f64,
    /// Windows per network call.
    #[arg(long, default_value_t = 32, value_parser = at_least_one)]
    pub batch: usize,
    /// Use the last epoch's weights instead of the best.
    #[arg(long)]
    pub last: bool,
    /// Predict in strips of rows streamed through the network and written
    /// to disk as they finish (automatic above 2^22 cells): bounded
    /// memory, the same values; writes the .npy grids only.
    #[arg(long)]
    pub tiled: bool,
    /// With --tiled: map rows held at a time (at least one crop).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..))]
    pub strip_rows: u64,
    /// Do not score the prediction against the scene's ground truth.
    #[arg(long)]
    pub no_score: bool,
    /// Pixels per cell of the pictures.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub px_per_cell: u32,
}

/// `--correction-weight`: a number, or the run's own choice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CorrectionWeight {
    Fixed(f64),
    Auto,
}

fn correction_weight(s: &str) -> std::result::Result<CorrectionWeight, String> {
    if s == "auto" {
        return Ok(CorrectionWeight::Auto);
    }
    match s.parse::<f64>() {
        Ok(w) if w.is_finite() => Ok(CorrectionWeight::Fixed(w)),
        _ => Err(format!(
            "\"{s}\" is neither a number nor auto (1: the network as trained, 0: its prior)"
        )),
    }
}

fn prior_mix(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(a) if (0.0..=1.0).contains(&a) => Ok(a),
        _ => Err(format!(
            "\"{s}\" is not a share between 0 (the network alone) and 1 (its prior)"
        )),
    }
}

/// Maps larger than this many cells are predicted in strips.
const TILED_ABOVE_CELLS: usize = 1 << 22;

pub fn predict(args: PredictArgs) -> Result<()> {
    if args.tiled && args.random_crops.is_some() {
        bail!("--random-crops places windows over the whole map: it cannot be tiled");
    }
    let device = crate::device()?;
    let predictor = Predictor::load(&args.run, args.last, device)?.with_stitching(Stitching {
        symmetries: if args.tta {
            Symmetry::ALL.to_vec()
        } else {
            Vec::new()
        },
        taper: args.taper,
    });
    let weight = match args.correction_weight {
        CorrectionWeight::Fixed(w) => w,
        CorrectionWeight::Auto => {
            let w = Predictor::saved_correction(&args.run)?.weight;
            println!("correction weight {w} (chosen on the run's validation maps)");
            w
        }
    };
    let predictor = predictor
        .with_correction_weight(weight)?
        .with_prior_mix(args.prior_mix)?;
    if let (Some(d), Some(s)) = (&args.data, &args.scene) {
        let dir = d.join(s);
        let meta = SceneMeta::read(&dir)?;
        if tiled(&args, meta.width * meta.height) {
            let mut rows = NpyRows::open(&dir.join("semantics.npy"))?;
            return predict_tiled(&args, &predictor, &meta.name, meta.cell_m, &mut rows);
        }
    }
    let scene = match (&args.data, &args.scene, &args.map) {
        (Some(d), Some(s), _) => Scene::read(&d.join(s))?,
        (None, _, Some(map)) => {
            let src = MapSource {
                name: map
                    .file_stem()
                    .map(|s| {
                        s.to_string_lossy().replace(
                            |c: char| !c.is_ascii_alphanumeric() && c != '-' && c != '_',
                            "_",
                        )
                    })
                    .unwrap_or_else(|| "map".into()),
                map: map.clone(),
                class_set: ClassSet::resolve(&args.classes)?,
                metres_per_pixel: args.metres_per_pixel.unwrap_or(0.0),
                shades: args.shades.clone(),
                tracks: None,
                reference: args.reference.clone(),
            };
            import_map(&src, &ImportOptions::default())?
        }
        _ => bail!("give --data and --scene, or --map"),
    };
    if scene.semantics.channels() != predictor.spec.in_channels() {
        bail!(
            "scene {} has {} semantic channels ({}), the model was trained on {}",
            scene.meta.name,
            scene.semantics.channels(),
            scene.meta.class_set.name,
            predictor.spec.in_channels()
        );
    }
    if tiled(&args, scene.meta.width * scene.meta.height) {
        let mut rows = &scene.semantics;
        return predict_tiled(
            &args,
            &predictor,
            &scene.meta.name,
            scene.meta.cell_m,
            &mut rows,
        );
    }
    let size = predictor.crop_size;
    let windows = match args.random_crops {
        Some(n) => {
            let (w, h) = (scene.meta.width.max(size), scene.meta.height.max(size));
            random_windows(w, h, size, n, 0)
        }
        None => predictor.scene_windows(&scene, args.stride.unwrap_or((size / 4).max(1)))?,
    };
    let bar = crate::progress_bar(1, "predicting");
    let start = Instant::now();
    let (grids, coverage) = predictor.predict_scene(&scene, &windows, args.batch)?;
    bar.finish_and_clear();
    println!(
        "{}: {} windows of {size} cells in {:.2} s, coverage {:.1}%",
        scene.meta.name,
        windows.len(),
        start.elapsed().as_secs_f64(),
        100.0 * coverage
    );
    std::fs::create_dir_all(&args.out)?;
    let name = &scene.meta.name;
    for (grid, &t) in grids.iter().zip(&predictor.spec.targets) {
        let npy = args.out.join(format!("{name}_{t}.npy"));
        write_npy(
            &npy,
            &[grid.height() as u64, grid.width() as u64],
            grid.data(),
        )?;
        save_png(
            &render_heatmap(grid, args.px_per_cell, None),
            &args.out.join(format!("{name}_{t}.png")),
        )?;
        if let Some(r) = &scene.reference {
            save_png(
                &render_heatmap(grid, args.px_per_cell, Some(r)),
                &args.out.join(format!("{name}_{t}_overlay.png")),
            )?;
        }
        if let Some(truth) = scene.target(t).filter(|_| !args.no_score) {
            if t.is_distribution() {
                let s = score(truth, grid, scene.meta.cell_m, GroundDistance::Manhattan)?;
                println!("{t} vs ground truth:");
                for line in s.to_string().lines() {
                    println!("    {line}");
                }
                save_png(
                    &render_comparison(truth, grid, args.px_per_cell),
                    &args.out.join(format!("{name}_{t}_vs_truth.png")),
                )?;
            } else {
                println!(
                    "{t}: mean absolute error {:.3} m/s over cells with ground truth",
                    speed_mae(truth, grid)
                );
            }
        }
    }
    println!("wrote predictions to {}", args.out.display());
    Ok(())
}

fn speed_mae(truth: &Grid, pred: &Grid) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for (&t, &p) in truth.data().iter().zip(pred.data()) {
        if t > 0.0 {
            s += (t - p).abs() as f64;
            n += 1;
        }
    }
    s / n.max(1) as f64
}

/// Whether a map of `cells` is predicted in strips: when asked, and for a
/// large map unless its windows are the paper's random ones.
fn tiled(args: &PredictArgs, cells: usize) -> bool {
    args.tiled || (args.random_crops.is_none() && cells > TILED_ABOVE_CELLS)
}

/// Streams the map through the network in strips and writes the grids.
fn predict_tiled(
    args: &PredictArgs,
    predictor: &Predictor,
    name: &str,
    cell_m: f64,
    rows: &mut dyn SemanticRows,
) -> Result<()> {
    in_output_dir(&args.out, || {
        write_tiled(args, predictor, name, cell_m, rows)
    })
}

/// Runs `write` with directory `out` made; if `write` fails and `out` did
/// not exist before, nothing of it stays behind, not even the directory.
fn in_output_dir(out: &Path, write: impl FnOnce() -> Result<()>) -> Result<()> {
    let created = !out.exists();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let result = write();
    if result.is_err() && created {
        let _ = std::fs::remove_dir_all(out);
    }
    result
}

/// [`predict_tiled`]'s work, in an existing output directory.
fn write_tiled(
    args: &PredictArgs,
    predictor: &Predictor,
    name: &str,
    cell_m: f64,
    rows: &mut dyn SemanticRows,
) -> Result<()> {
    let (_, w, h) = rows.shape();
    let outputs: Vec<PathBuf> = predictor
        .spec
        .targets
        .iter()
        .map(|t| args.out.join(format!("{name}_{t}.npy")))
        .collect();
    let options = TiledOptions {
        stride: args.stride.unwrap_or((predictor.crop_size / 4).max(1)),
        batch: args.batch,
        strip_rows: args.strip_rows as usize,
    };
    let bar = crate::progress_bar(1, "predicting");
    let start = Instant::now();
    let summary =
        predictor.predict_tiled(rows, cell_m, &options, &outputs, &mut |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        })?;
    bar.finish_and_clear();
    println!(
        "{name}: {w} x {h} cells in strips of {} rows, {} windows of {} cells in {:.2} s, coverage {:.1}%",
        options.strip_rows.max(predictor.crop_size),
        summary.windows,
        predictor.crop_size,
        start.elapsed().as_secs_f64(),
        100.0 * summary.coverage
    );
    for p in &outputs {
        println!("wrote {}", p.display());
    }
    println!(
        "(tiled: no pictures and no scores; `semapp score` scores a grid against ground truth)"
    );
    Ok(())
}
