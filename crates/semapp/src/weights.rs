//! `semapp weights`: a run's weights to and from safetensors files in
//! PyTorch's layout (MAE's `models_mae.py` key names for the ViTs).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;

use semapp_core::dataset::Target;
use semapp_core::export::weights::{export_run, import_run, ForeignNetwork};
use semapp_core::models::ModelSpec;

use crate::train::{ModelArg, PresetArg};
use semapp_core::semantics::ClassSet;

#[derive(Subcommand)]
pub enum WeightsCommand {
    /// Write a run's weights as a safetensors file PyTorch loads (the run's
    /// configuration and prior travel in its metadata).
    #[command(
        after_help = "Keys and layouts: semapp2 / MAE-semapp2 as MAE's models_mae.py \
        (patch_embed.proj, blocks.N.attn.qkv, blocks.N.mlp.fc1, ..., linear weights [out, in]), \
        CNN-31 as bench/pytorch/models.py.\n\n\
        Example:\n  semapp weights export --run runs/coupa3 --out coupa3.safetensors\n  \
        python -c \"from safetensors.torch import load_file; print(list(load_file('coupa3.safetensors')))\""
    )]
    Export {
        /// Run directory (made by `semapp train` or `semapp eval crossval`).
        #[arg(long)]
        run: PathBuf,
        /// The last epoch's weights instead of the best.
        #[arg(long)]
        last: bool,
        /// The safetensors file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Make a run directory from a safetensors file: an export of ours, or weights from
    /// elsewhere in the same layout (then say which network they are).
    #[command(
        after_help = "Examples:\n  semapp weights import coupa3.safetensors --out runs/coupa3-back\n  \
        semapp weights import theirs.safetensors --model semapp2 --preset base --classes sdd13 \
        --crop 64 --patch 8 --out runs/theirs"
    )]
    Import {
        /// The safetensors file.
        file: PathBuf,
        /// Run directory to create (refused if it holds a run).
        #[arg(long)]
        out: PathBuf,
        /// For weights from elsewhere: their network.
        #[arg(long, value_enum)]
        model: Option<ModelArg>,
        /// Their preset (default tiny / cnn31).
        #[arg(long, value_enum, requires = "model")]
        preset: Option<PresetArg>,
        /// Their input classes: sdd13, sdd9, ynet5 or a labelmap.txt.
        #[arg(long, default_value = "sdd13")]
        classes: String,
        /// Their crop side in cells.
        #[arg(long, default_value_t = 64, value_parser = crate::train::crop_side)]
        crop: usize,
        /// Their patch side in cells (ViTs).
        #[arg(long, default_value_t = 8, value_parser = crate::train::patch_side)]
        patch: usize,
        /// Their outputs, in order (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "occupancy")]
        targets: Vec<Target>,
    },
}

pub fn run(cmd: WeightsCommand) -> Result<()> {
    match cmd {
        WeightsCommand::Export { run, last, out } => {
            export_run(&run, last, &out).with_context(|| format!("exporting {}", run.display()))?;
            println!("{}: weights of {}", out.display(), run.display());
        }
        WeightsCommand::Import {
            file,
            out,
            model,
            preset,
            classes,
            crop,
            patch,
            targets,
        } => {
            let foreign = match model {
                Some(m) => {
                    let kind = m.kind();
                    let preset = PresetArg::for_model(preset, kind)?;
                    let channels = ClassSet::resolve(&classes)?.len();
                    let spec = ModelSpec::new(kind, &preset, channels, targets, crop, patch, 0.0)?;
                    Some(ForeignNetwork {
                        spec,
                        crop_size: crop,
                    })
                }
                None => None,
            };
            let config = import_run(&file, &out, foreign)
                .with_context(|| format!("importing {}", file.display()))?;
            println!(
                "{}: run of {} {} ({} classes in, {} out), predicts with `semapp predict --run {}`",
                out.display(),
                config.model.kind.name(),
                config.model.preset,
                config.model.in_channels(),
                config.model.targets.len(),
                out.display()
            );
        }
    }
    Ok(())
}
