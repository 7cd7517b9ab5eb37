//! The networks: semapp2 (ViT autoencoder), MAE-semapp2 (the same with
//! patch masking) and semapp (FC-DenseNet). Written once against burn's
//! tensor API; the backend is the runtime [`Device`] (flex on CPU by
//! default, wgpu or CUDA with the matching features).

pub mod densenet;
pub mod safetensors;
pub mod vit;

use std::path::Path;

use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot};
use serde::{Deserialize, Serialize};

use crate::dataset::Target;
use crate::grid::Layers;

/// The runtime backend device every network and tensor lives on.
pub use burn::prelude::Device;
pub use densenet::{DenseNet, DenseNetConfig, DenseNetPreset};
pub use vit::{PatchMask, Vit, VitConfig, VitPreset};

#[derive(Debug, thiserror::Error)]
pub enum ModelsError {
    #[error("invalid model configuration: {0}")]
    Config(String),
    #[error("unknown model \"{0}\": use semapp2, mae-semapp2 or semapp")]
    UnknownKind(String),
    #[error("unknown preset \"{preset}\" for {kind}: use {options}")]
    UnknownPreset {
        kind: String,
        preset: String,
        options: String,
    },
    #[error("{path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("device \"{0}\" is not available in this build: {1}")]
    Device(String, &'static str),
}

/// A compute device by name: `flex` (CPU, always built), `wgpu` (Vulkan,
/// Metal, DX12; build with `--features wgpu`), `cuda` (build with
/// `--features cuda`), or `auto` (the first GPU built in, else flex).
pub fn device_by_name(name: &str) -> Result<Device, ModelsError> {
    match name {
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => Err(ModelsError::Device(
            name.into(),
            "rebuild with --features wgpu",
        )),
        #[cfg(feature = "cuda")]
        "cuda" => Ok(Device::cuda(0)),
        #[cfg(not(feature = "cuda"))]
        "cuda" => Err(ModelsError::Device(
            name.into(),
            "rebuild with --features cuda",
        )),
        "auto" => {
            #[cfg(feature = "cuda")]
            return Ok(Device::cuda(0));
            #[cfg(all(feature = "wgpu", not(feature = "cuda")))]
            return Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice));
            #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
            return Ok(Device::flex());
        }
        _ => Err(ModelsError::Device(
            name.into(),
            "use flex, wgpu, cuda or auto",
        )),
    }
}

/// The three networks of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// ViT autoencoder (mask ratio 0).
    Semapp2,
    /// ViT autoencoder trained with random patch masking.
    MaeSemapp2,
    /// FC-DenseNet baseline.
    Semapp,
}

impl ModelKind {
    /// The preset a model gets when none is named: the CPU-sized ViT, the
    /// paper's CNN.
    pub fn default_preset(self) -> &'static str {
        match self {
            ModelKind::Semapp2 | ModelKind::MaeSemapp2 => "tiny",
            ModelKind::Semapp => "cnn31",
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Semapp2 => "semapp2",
            ModelKind::MaeSemapp2 => "mae-semapp2",
            ModelKind::Semapp => "semapp",
        }
    }

    pub fn parse(s: &str) -> Result<Self, ModelsError> {
        match s {
            "semapp2" | "vit" => Ok(ModelKind::Semapp2),
            "mae-semapp2" | "mae" => Ok(ModelKind::MaeSemapp2),
            "semapp" | "cnn" => Ok(ModelKind::Semapp),
            other => Err(ModelsError::UnknownKind(other.into())),
        }
    }
}

impl std::fmt::Display for ModelKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything needed to rebuild a network: saved beside its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    pub kind: ModelKind,
    pub preset: String,
    /// Targets predicted, one output channel each, in order.
    pub targets: Vec<Target>,
    /// Fraction of patches hidden from the encoder during training (ViT only).
    pub mask_ratio: f64,
    pub arch: Arch,
}

/// The architecture behind a [`ModelSpec`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum Arch {
    Vit(VitConfig),
    DenseNet(DenseNetConfig),
}

impl ModelSpec {
    /// A model by kind and preset name (ViT: tiny, small, base, large,
    /// large-paper, huge; CNN: cnn31, fcdensenet56/67/103).
    pub fn new(
        kind: ModelKind,
        preset: &str,
        in_channels: usize,
        targets: Vec<Target>,
        crop: usize,
        patch: usize,
        mask_ratio: f64,
    ) -> Result<Self, ModelsError> {
        let out = targets.len();
        let arch = match kind {
            ModelKind::Semapp2 | ModelKind::MaeSemapp2 => {
                let p = VitPreset::parse(preset).ok_or_else(|| ModelsError::UnknownPreset {
                    kind: kind.name().into(),
                    preset: preset.into(),
                    options: VitPreset::ALL.map(|p| p.name()).join(", "),
                })?;
                let cfg = VitConfig::preset(p, in_channels, out, crop, patch);
                cfg.validate()?;
                Arch::Vit(cfg)
            }
            ModelKind::Semapp => {
                let p =
                    DenseNetPreset::parse(preset).ok_or_else(|| ModelsError::UnknownPreset {
                        kind: kind.name().into(),
                        preset: preset.into(),
                        options: DenseNetPreset::ALL.map(|p| p.name()).join(", "),
                    })?;
                let cfg = DenseNetConfig::preset(p, in_channels, out);
                if !crop.is_multiple_of(cfg.divisor()) {
                    return Err(ModelsError::Config(format!(
                        "{preset} halves the crop {} times: crop size {crop} must be divisible by {}",
                        cfg.down_layers.len(),
                        cfg.divisor()
                    )));
                }
                Arch::DenseNet(cfg)
            }
        };
        let mask_ratio = match kind {
            ModelKind::Semapp2 | ModelKind::Semapp => 0.0,
            ModelKind::MaeSemapp2 => mask_ratio,
        };
        if !(0.0..1.0).contains(&mask_ratio) {
            return Err(ModelsError::Config(format!(
                "mask ratio {mask_ratio} must be in [0, 1)"
            )));
        }
        if targets.is_empty() {
            return Err(ModelsError::Config("at least one target".into()));
        }
        Ok(Self {
            kind,
            preset: preset.into(),
            targets,
            mask_ratio,
            arch,
        })
    }

    /// The same network with dropout probability `p` while training instead
    /// of its preset's: in the CNN's dense blocks and transitions, in every
    /// block of a ViT (whose presets have none).
    pub fn with_dropout(mut self, p: f64) -> Result<Self, ModelsError> {
        if !(0.0..1.0).contains(&p) {
            return Err(ModelsError::Config(format!(
                "dropout {p} must be in [0, 1)"
            )));
        }
        match &mut self.arch {
            Arch::DenseNet(c) => c.dropout = p,
            Arch::Vit(c) => c.dropout = p,
        }
        Ok(self)
    }

    pub fn in_channels(&self) -> usize {
        match &self.arch {
            Arch::Vit(c) => c.in_channels,
            Arch::DenseNet(c) => c.in_channels,
        }
    }

    pub fn init(&self, device: &Device) -> Result<Network, ModelsError> {
        Ok(match &self.arch {
            Arch::Vit(c) => Network::Vit(c.init(device)?),
            Arch::DenseNet(c) => Network::DenseNet(c.init(device)?),
        })
    }
}

/// A network of any kind.
// One network lives per run and is moved through the optimiser by value;
// boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Module, Debug)]
pub enum Network {
    Vit(Vit),
    DenseNet(DenseNet),
}

impl Network {
    /// Predictions in [0, 1], `[B, targets, S, S]`. `mask` applies to ViTs only.
    pub fn forward(&self, x: Tensor<4>, mask: Option<&PatchMask>) -> Tensor<4> {
        match self {
            Network::Vit(v) => v.forward(x, mask),
            Network::DenseNet(d) => d.forward(x),
        }
    }

    /// The unbounded output before the paper's activation, `[B, targets, S,
    /// S]`: a log-intensity (see `objective::Objective::Poisson`).
    pub fn log_intensity(&self, x: Tensor<4>, mask: Option<&PatchMask>) -> Tensor<4> {
        match self {
            Network::Vit(v) => v.log_intensity(x, mask),
            Network::DenseNet(d) => d.log_intensity(x),
        }
    }

    /// Batch-norm statistics recomputed on `batches` as the network predicts
    /// (the CNN's, see [`DenseNet::recalibrate_batch_norms`]); the ViTs use
    /// layer norms, which keep no statistics, and are returned as they are.
    pub fn recalibrate_batch_norms(self, batches: &[Tensor<4>]) -> Self {
        match self {
            Network::Vit(v) => Network::Vit(v),
            Network::DenseNet(d) => Network::DenseNet(d.recalibrate_batch_norms(batches)),
        }
    }

    /// The network with its last layer zeroed: an untrained network then
    /// adds nothing to the prior it corrects.
    pub fn zero_head(self) -> Self {
        match self {
            Network::Vit(v) => Network::Vit(v.zero_head()),
            Network::DenseNet(d) => Network::DenseNet(d.zero_head()),
        }
    }

    /// Writes the weights (burnpack format).
    pub fn save(&self, path: &Path) -> Result<(), ModelsError> {
        let mut store = BurnpackStore::from_file(path).overwrite(true);
        self.save_into(&mut store)
            .map_err(|e| ModelsError::Checkpoint {
                path: path.display().to_string(),
                message: e.to_string(),
            })
    }

    /// Loads weights written by [`Network::save`] into a network built from the same spec.
    pub fn load(spec: &ModelSpec, path: &Path, device: &Device) -> Result<Self, ModelsError> {
        let mut net = spec.init(device)?;
        let mut store = BurnpackStore::from_file(path);
        net.load_from(&mut store)
            .map_err(|e| ModelsError::Checkpoint {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
        Ok(net)
    }
}

/// Stacks equally sized `[C, S, S]` layers into a `[B, C, S, S]` tensor.
pub fn batch_tensor(items: &[&Layers], device: &Device) -> Tensor<4> {
    let (c, h, w) = items
        .first()
        .map_or((0, 0, 0), |l| (l.channels(), l.height(), l.width()));
    let mut data = Vec::with_capacity(items.len() * c * h * w);
    for l in items {
        data.extend_from_slice(l.data());
    }
    Tensor::from_data(TensorData::new(data, [items.len(), c, h, w]), device)
}

/// Splits a `[B, C, S, S]` tensor into `B` layers.
pub fn unbatch(t: Tensor<4>) -> Vec<Layers> {
    let [b, c, h, w] = t.dims();
    let data: Vec<f32> = t
        .into_data()
        .convert::<f32>()
        .try_into_vec()
        .unwrap_or_default();
    let n = c * h * w;
    (0..b)
        .filter_map(|i| Layers::from_vec(c, w, h, data[i * n..(i + 1) * n].to_vec()))
        .collect()
}

#[cfg(test)]
mod tests;
