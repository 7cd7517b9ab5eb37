//! A training run's weights in and out of burn: a safetensors file in
//! PyTorch's layout (see [`crate::models::safetensors`]) whose metadata
//! carries the run's `config.json` (and fitted prior), so that an export
//! imports back as the same run; a file from elsewhere imports given the
//! network it holds.

use std::path::Path;

use super::{ExportError, Result};
use crate::crops::{CropSampler, Symmetry};
use crate::io::{read_json, read_to_string, write_json};
use crate::models::safetensors::read_metadata;
use crate::models::{Device, ModelSpec, Network};
use crate::objective::{Objective, TargetScale};
use crate::predict::PRIOR_FILE;
use crate::train::{Recipe, Selection, TrainConfig};

/// Metadata key of the run's `config.json`.
pub const META_CONFIG: &str = "semapp.config";
/// Metadata key of the run's fitted prior (`prior.json`), when it has one.
pub const META_PRIOR: &str = "semapp.prior";

/// Writes the best (or, with `last`, the latest) weights of the run in
/// `run_dir` to `out`.
pub fn export_run(run_dir: &Path, last: bool, out: &Path) -> Result<()> {
    let config_path = run_dir.join("config.json");
    if !config_path.is_file() {
        return Err(ExportError::Invalid(format!(
            "{}: not found: is {} a run directory (made by `semapp train`)?",
            config_path.display(),
            run_dir.display()
        )));
    }
    let config: TrainConfig = read_json(&config_path)?;
    let weights = run_dir.join(if last { "last.bpk" } else { "best.bpk" });
    if !weights.is_file() {
        return Err(ExportError::Invalid(format!(
            "{}: not found (has an epoch finished?)",
            weights.display()
        )));
    }
    let net = Network::load(&config.model, &weights, &Device::flex())?;
    let mut meta = vec![(META_CONFIG.to_string(), read_to_string(&config_path)?)];
    let prior = run_dir.join(PRIOR_FILE);
    if prior.is_file() {
        meta.push((META_PRIOR.to_string(), read_to_string(&prior)?));
    }
    // Written beside `out` and renamed, so a failed export leaves nothing.
    let tmp = with_suffix(out, ".partial");
    net.save_safetensors(&config.model, &tmp, &meta)
        .inspect_err(|_| {
            let _ = std::fs::remove_file(&tmp);
        })?;
    crate::io::rename(&tmp, out)?;
    Ok(())
}

/// The network a safetensors file from elsewhere holds.
#[derive(Debug, Clone)]
pub struct ForeignNetwork {
    pub spec: ModelSpec,
    /// The crop side it predicts windows of.
    pub crop_size: usize,
}

/// Makes the run directory `out_dir` (refused if it holds a run) from a
/// safetensors file: the network, configuration and prior its metadata
/// describes, or the `foreign` network (with the paper's objective) when
/// given. The run predicts like the exported one.
pub fn import_run(
    file: &Path,
    out_dir: &Path,
    foreign: Option<ForeignNetwork>,
) -> Result<TrainConfig> {
    if out_dir.join("config.json").exists() {
        return Err(ExportError::Invalid(format!(
            "{} already holds a run: choose another directory",
            out_dir.display()
        )));
    }
    if !file.is_file() {
        return Err(ExportError::Invalid(format!(
            "{}: not found",
            file.display()
        )));
    }
    let meta = read_metadata(file)?;
    let (config, prior) = match (meta.get(META_CONFIG), foreign) {
        (Some(text), None) => {
            let config: TrainConfig = serde_json::from_str(text).map_err(|e| {
                ExportError::Invalid(format!("{}: its {META_CONFIG}: {e}", file.display()))
            })?;
            (config, meta.get(META_PRIOR).cloned())
        }
        (_, Some(f)) => (foreign_config(f, file), None),
        (None, None) => {
            return Err(ExportError::Invalid(format!(
                "{}: no semapp run in its metadata; say which network it holds \
                 (--model, --preset, --classes, --crop, --patch)",
                file.display()
            )))
        }
    };
    if config.objective.prior().is_some() && prior.is_none() {
        return Err(ExportError::Invalid(format!(
            "{}: the run corrects a prior, but the file has no {META_PRIOR}",
            file.display()
        )));
    }
    let net = Network::load_safetensors(&config.model, file, &Device::flex())?;
    // Everything goes into a sibling directory renamed into place at the end.
    let parent = match out_dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
        _ => std::path::PathBuf::from("."),
    };
    crate::io::create_dir_all(&parent)?;
    let staging = tempfile::Builder::new()
        .prefix(".import-")
        .tempdir_in(&parent)
        .map_err(crate::io::at(&parent))?;
    write_json(&staging.path().join("config.json"), &config)?;
    if let Some(p) = &prior {
        crate::io::atomic_write(&staging.path().join(PRIOR_FILE), p.as_bytes())?;
    }
    net.save(&staging.path().join("best.bpk"))?;
    if out_dir.exists() {
        // An empty directory (no run in it, checked above) is replaced.
        std::fs::remove_dir(out_dir).map_err(crate::io::at(out_dir))?;
    }
    let staged = staging.keep();
    crate::io::rename(&staged, out_dir)?;
    Ok(config)
}

/// A run configuration for weights trained elsewhere: the paper's
/// objective and target scale, nothing to resume.
fn foreign_config(foreign: ForeignNetwork, file: &Path) -> TrainConfig {
    TrainConfig {
        recipe: Recipe::for_kind(foreign.spec.kind),
        model: foreign.spec,
        crops: CropSampler {
            size: foreign.crop_size,
            ..CropSampler::default()
        },
        symmetries: Symmetry::PAPER.to_vec(),
        val_crops_per_scene: 0,
        target_scale: TargetScale::Max,
        train_scenes: Vec::new(),
        val_scenes: Vec::new(),
        seed: 0,
        dataset: format!("imported from {}", file.display()),
        objective: Objective::Paper,
        selection: Selection::ValLoss,
        val_stride: 16,
        loglinear: Default::default(),
        init: None,
        cross_fit_prior: None,
    }
}

fn with_suffix(path: &Path, suffix: &str) -> std::path::PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(suffix);
    s.into()
}
