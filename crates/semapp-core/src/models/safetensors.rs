//! Weights as safetensors files that PyTorch loads into the authors'
//! structure: semapp2 and MAE-semapp2 under the key names and layouts of
//! MAE's `models_mae.py` (`patch_embed.proj`, `blocks.N.mlp.fc1`, ...,
//! linear weights `[out, in]`, LayerNorm `weight` / `bias`), CNN-31 under
//! those of `bench/pytorch/models.py`. MAE keeps its fixed sin-cos
//! positional embeddings in its state dict (`pos_embed`,
//! `decoder_pos_embed`); burn computes them, so they are added on export
//! and checked on import. The file's metadata carries semapp's own
//! description of the run, so an export imports back as the same run.

use std::collections::HashMap;
use std::path::Path;

use burn::store::{
    BurnToPyTorchAdapter, KeyRemapper, ModuleSnapshot, PyTorchToBurnAdapter, SafetensorsStore,
};

use safetensors::tensor::{Dtype, TensorView};

use super::vit::sincos_2d;
use super::{Arch, Device, ModelSpec, ModelsError, Network};

/// burn's parameter paths that differ from `models_mae.py`'s keys: the
/// patch embedding is a bare convolution here (`PatchEmbed.proj` there) and
/// each block's MLP layers sit in the block (in `Block.mlp` there).
const TO_TORCH: [(&str, &str); 2] = [
    (r"^patch_embed\.(weight|bias)$", "patch_embed.proj.$1"),
    (
        r"^(decoder_blocks|blocks)\.(\d+)\.(fc[12])\.",
        "$1.$2.mlp.$3.",
    ),
];
const FROM_TORCH: [(&str, &str); 2] = [
    (r"^patch_embed\.proj\.(weight|bias)$", "patch_embed.$1"),
    (
        r"^(decoder_blocks|blocks)\.(\d+)\.mlp\.(fc[12])\.",
        "$1.$2.$3.",
    ),
];

fn remapper(patterns: &[(&str, &str)]) -> KeyRemapper {
    // The patterns are constants, tested below: a failure is a bug here.
    KeyRemapper::from_patterns(patterns.to_vec()).unwrap_or_default()
}

fn checkpoint(path: &Path, e: impl ToString) -> ModelsError {
    ModelsError::Checkpoint {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// MAE's fixed positional embeddings of a ViT spec (`[1, L + 1, D]` each).
fn fixed_embeddings(spec: &ModelSpec) -> Vec<(&'static str, Vec<usize>, Vec<f32>)> {
    let Arch::Vit(c) = &spec.arch else {
        return Vec::new();
    };
    let grid = c.img_size / c.patch;
    let tokens = grid * grid + 1;
    vec![
        (
            "pos_embed",
            vec![1, tokens, c.embed_dim],
            sincos_2d(c.embed_dim, grid, true),
        ),
        (
            "decoder_pos_embed",
            vec![1, tokens, c.decoder_dim],
            sincos_2d(c.decoder_dim, grid, true),
        ),
    ]
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl Network {
    /// Writes the weights of `spec`'s network to `path` in PyTorch's layout
    /// and names, with `metadata` (string pairs) in the file's header.
    pub fn save_safetensors(
        &self,
        spec: &ModelSpec,
        path: &Path,
        metadata: &[(String, String)],
    ) -> Result<(), ModelsError> {
        let mut store = SafetensorsStore::from_bytes(None)
            .with_to_adapter(BurnToPyTorchAdapter)
            .remap(remapper(&TO_TORCH));
        for (k, v) in metadata {
            store = store.metadata(k.clone(), v.clone());
        }
        match self {
            Network::Vit(v) => v.save_into(&mut store),
            Network::DenseNet(d) => d.save_into(&mut store),
        }
        .map_err(|e| checkpoint(path, e))?;
        let bytes = store.get_bytes().map_err(|e| checkpoint(path, e))?;
        let fixed = fixed_embeddings(spec);
        if fixed.is_empty() {
            return crate::io::atomic_write(path, &bytes).map_err(|e| checkpoint(path, e));
        }
        let file =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| checkpoint(path, e))?;
        let header = read_header(&bytes, path)?;
        let fixed_bytes: Vec<(String, Vec<usize>, Vec<u8>)> = fixed
            .into_iter()
            .map(|(k, shape, v)| (k.to_string(), shape, le_bytes(&v)))
            .collect();
        let mut views: Vec<(String, TensorView<'_>)> = file.tensors();
        for (k, shape, b) in &fixed_bytes {
            let view =
                TensorView::new(Dtype::F32, shape.clone(), b).map_err(|e| checkpoint(path, e))?;
            views.push((k.clone(), view));
        }
        let out = safetensors::serialize(views, Some(header)).map_err(|e| checkpoint(path, e))?;
        crate::io::atomic_write(path, &out).map_err(|e| checkpoint(path, e))
    }

    /// Builds `spec`'s network and loads every one of its weights from a
    /// safetensors file in PyTorch's layout and names (missing, extra or
    /// misshapen tensors are errors; MAE's fixed positional embeddings must
    /// be the ones burn computes).
    pub fn load_safetensors(
        spec: &ModelSpec,
        path: &Path,
        device: &Device,
    ) -> Result<Self, ModelsError> {
        if !path.is_file() {
            return Err(checkpoint(path, "not found"));
        }
        let bytes = std::fs::read(path).map_err(|e| checkpoint(path, e))?;
        let fixed = fixed_embeddings(spec);
        {
            let file =
                safetensors::SafeTensors::deserialize(&bytes).map_err(|e| checkpoint(path, e))?;
            for (k, shape, want) in &fixed {
                let Ok(t) = file.tensor(k) else { continue };
                let got: Vec<f32> = t
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                let differs = t.dtype() != Dtype::F32
                    || t.shape() != shape.as_slice()
                    || got.iter().zip(want).any(|(a, b)| (a - b).abs() > 1e-5);
                if differs {
                    return Err(checkpoint(
                        path,
                        format!(
                            "{k} is not MAE's fixed sin-cos embedding for this network                              ({:?} {:?}, expected F32 {shape:?})",
                            t.dtype(),
                            t.shape()
                        ),
                    ));
                }
            }
        }
        let mut net = spec.init(device)?;
        let mut store = SafetensorsStore::from_bytes(Some(bytes))
            .with_from_adapter(PyTorchToBurnAdapter)
            .remap(remapper(&FROM_TORCH))
            .allow_partial(false)
            .validate(true);
        let result = match &mut net {
            Network::Vit(v) => v.load_from(&mut store),
            Network::DenseNet(d) => d.load_from(&mut store),
        }
        .map_err(|e| checkpoint(path, e))?;
        let unused: Vec<&String> = result
            .unused
            .iter()
            .filter(|k| !fixed.iter().any(|(f, _, _)| f == k))
            .collect();
        if !result.missing.is_empty() || !unused.is_empty() || !result.errors.is_empty() {
            return Err(checkpoint(
                path,
                format!(
                    "does not fit {} {}: missing {:?}, not used {:?}, errors {:?}",
                    spec.kind.name(),
                    spec.preset,
                    result.missing,
                    unused,
                    result.errors
                ),
            ));
        }
        Ok(net)
    }
}

fn read_header(bytes: &[u8], path: &Path) -> Result<HashMap<String, String>, ModelsError> {
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(bytes).map_err(|e| checkpoint(path, e))?;
    Ok(meta.metadata().clone().unwrap_or_default())
}

/// The string metadata of a safetensors file's header (empty if it has none).
pub fn read_metadata(path: &Path) -> Result<HashMap<String, String>, ModelsError> {
    let bytes = std::fs::read(path).map_err(|e| checkpoint(path, e))?;
    read_header(&bytes, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Target;
    use crate::models::ModelKind;
    use burn::prelude::*;

    fn spec(kind: ModelKind, preset: &str) -> ModelSpec {
        ModelSpec::new(kind, preset, 5, vec![Target::Occupancy], 16, 4, 0.0).unwrap()
    }

    /// The file holds models_mae.py's keys in PyTorch's layouts, and loads
    /// back into the same network exactly.
    #[test]
    fn vit_weights_round_trip_under_models_mae_names() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("vit.safetensors");
        let device = Device::flex();
        let spec = spec(ModelKind::Semapp2, "tiny");
        let net = spec.init(&device).unwrap();
        let meta = vec![("semapp.note".to_string(), "x".to_string())];
        net.save_safetensors(&spec, &path, &meta).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let shape = |k: &str| file.tensor(k).map(|t| t.shape().to_vec());
        let d = 192; // semapp2 tiny's width
        assert_eq!(shape("patch_embed.proj.weight").unwrap(), [d, 5, 4, 4]);
        assert_eq!(shape("blocks.0.attn.qkv.weight").unwrap(), [3 * d, d]);
        assert!(shape("blocks.0.mlp.fc1.weight").is_ok());
        assert!(shape("blocks.0.norm1.weight").is_ok() && shape("norm.bias").is_ok());
        assert!(shape("decoder_blocks.0.mlp.fc2.bias").is_ok());
        assert!(shape("blocks.0.fc1.weight").is_err() && shape("norm.gamma").is_err());
        // 16-cell crops of 4-cell patches: 16 patches and the class token.
        assert_eq!(shape("pos_embed").unwrap(), [1, 17, d]);
        assert_eq!(shape("decoder_pos_embed").unwrap(), [1, 17, 128]);
        assert_eq!(
            read_metadata(&path).unwrap().get("semapp.note").unwrap(),
            "x"
        );
        let back = Network::load_safetensors(&spec, &path, &device).unwrap();
        let x = Tensor::<4>::random([2, 5, 16, 16], burn::tensor::Distribution::Default, &device);
        let (a, b) = (net.forward(x.clone(), None), back.forward(x, None));
        let diff: f32 = (a - b).abs().max().into_scalar();
        assert_eq!(diff, 0.0);
        // Another positional embedding would change every prediction: refused.
        let zeros = vec![0u8; 17 * d * 4];
        let mut views = file.tensors();
        views.retain(|(k, _)| k != "pos_embed");
        views.push((
            "pos_embed".into(),
            TensorView::new(Dtype::F32, vec![1, 17, d], &zeros).unwrap(),
        ));
        let bad = dir.path().join("bad.safetensors");
        safetensors::serialize_to_file(views, None, &bad).unwrap();
        let e = Network::load_safetensors(&spec, &bad, &device)
            .unwrap_err()
            .to_string();
        assert!(e.contains("pos_embed"), "{e}");
    }

    #[test]
    fn weights_of_another_network_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cnn.safetensors");
        let device = Device::flex();
        let cnn = spec(ModelKind::Semapp, "cnn31");
        cnn.init(&device)
            .unwrap()
            .save_safetensors(&cnn, &path, &[])
            .unwrap();
        let e = Network::load_safetensors(&spec(ModelKind::Semapp2, "tiny"), &path, &device)
            .unwrap_err()
            .to_string();
        assert!(e.contains("cnn.safetensors"), "{e}");
        let missing = dir.path().join("none.safetensors");
        let e = Network::load_safetensors(&spec(ModelKind::Semapp, "cnn31"), &missing, &device)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("none.safetensors") && e.contains("not found"),
            "{e}"
        );
    }
}
