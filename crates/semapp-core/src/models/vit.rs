//! semapp2 and MAE-semapp2: a ViT encoder-decoder in the style of MAE
//! (He et al. 2021), mapping a semantic crop to prior grids.
//!
//! Patch embedding (conv, kernel = stride = patch), fixed 2-D sin-cos
//! positional embeddings, a class token, pre-norm Transformer blocks, a
//! narrower decoder with its own positional embeddings, a linear head to
//! `patch * patch * out_channels` values per patch, unpatchify, sigmoid.
//! With a mask ratio above 0 (MAE-semapp2), training hides a random subset
//! of patches from the encoder (argsort-of-noise shuffling) and the decoder
//! fills them with a learned mask token. An optional dropout (0 in every
//! preset, as MAE's) regularises training: on the attention's merged heads
//! before their projection and on the MLP's hidden units before `fc2`.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{DropoutConfig, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Distribution, Int};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ModelsError;
use crate::kernels::attention::attention;
use crate::kernels::gelu::gelu;
use crate::kernels::layer_norm::layer_norm;
use crate::kernels::linear::{apply_linear, linear_layer};
use crate::kernels::residual::residual_add;

/// LayerNorm epsilon of every norm (MAE's `partial(nn.LayerNorm, eps=1e-6)`).
const LN_EPS: f64 = 1e-6;

/// Architecture of a ViT autoencoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    /// Crop side in cells (must be divisible by `patch`).
    pub img_size: usize,
    pub patch: usize,
    pub embed_dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub decoder_dim: usize,
    pub decoder_depth: usize,
    pub decoder_heads: usize,
    pub mlp_ratio: f64,
    /// Dropout probability in every block while training (0: none, the
    /// presets'; absent from configurations written before it existed).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub dropout: f64,
}

fn is_zero(p: &f64) -> bool {
    *p == 0.0
}

/// Named sizes. `Large8` is the authors' code (decoder depth 8), `Large1` the
/// paper's text (decoder depth 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VitPreset {
    Tiny,
    Small,
    Base,
    Large8,
    Large1,
    Huge,
}

impl VitPreset {
    pub const ALL: [VitPreset; 6] = [
        VitPreset::Tiny,
        VitPreset::Small,
        VitPreset::Base,
        VitPreset::Large8,
        VitPreset::Large1,
        VitPreset::Huge,
    ];

    pub fn name(self) -> &'static str {
        match self {
            VitPreset::Tiny => "tiny",
            VitPreset::Small => "small",
            VitPreset::Base => "base",
            VitPreset::Large8 => "large",
            VitPreset::Large1 => "large-paper",
            VitPreset::Huge => "huge",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }

    /// (width, depth, heads, decoder width, decoder depth, decoder heads, mlp ratio)
    fn dims(self) -> (usize, usize, usize, usize, usize, usize, f64) {
        match self {
            VitPreset::Tiny => (192, 6, 3, 128, 2, 4, 4.0),
            VitPreset::Small => (384, 12, 6, 512, 8, 16, 4.0),
            VitPreset::Base => (768, 12, 12, 512, 8, 16, 4.0),
            VitPreset::Large8 => (1024, 24, 16, 512, 8, 16, 4.0),
            VitPreset::Large1 => (1024, 24, 16, 512, 1, 16, 4.0),
            VitPreset::Huge => (1280, 32, 16, 512, 8, 16, 4.0),
        }
    }
}

impl VitConfig {
    pub fn preset(
        preset: VitPreset,
        in_channels: usize,
        out_channels: usize,
        img_size: usize,
        patch: usize,
    ) -> Self {
        let (embed_dim, depth, heads, decoder_dim, decoder_depth, decoder_heads, mlp_ratio) =
            preset.dims();
        Self {
            in_channels,
            out_channels,
            img_size,
            patch,
            embed_dim,
            depth,
            heads,
            decoder_dim,
            decoder_depth,
            decoder_heads,
            mlp_ratio,
            dropout: 0.0,
        }
    }

    pub fn grid(&self) -> usize {
        self.img_size / self.patch
    }

    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    pub fn validate(&self) -> Result<(), ModelsError> {
        let bad = |m: String| Err(ModelsError::Config(m));
        if self.patch == 0 || self.img_size == 0 || !self.img_size.is_multiple_of(self.patch) {
            return bad(format!(
                "crop size {} must be a positive multiple of the patch size {}",
                self.img_size, self.patch
            ));
        }
        if !self.embed_dim.is_multiple_of(self.heads)
            || !self.decoder_dim.is_multiple_of(self.decoder_heads)
        {
            return bad(format!(
                "widths ({}, {}) must be divisible by their head counts ({}, {})",
                self.embed_dim, self.decoder_dim, self.heads, self.decoder_heads
            ));
        }
        if !self.embed_dim.is_multiple_of(4) || !self.decoder_dim.is_multiple_of(4) {
            return bad("2-D sin-cos embeddings need widths divisible by 4".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout {} must be in [0, 1)", self.dropout));
        }
        if self.in_channels == 0 || self.out_channels == 0 {
            return bad("a model needs at least one input and one output channel".into());
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> Result<Vit, ModelsError> {
        self.validate()?;
        let d = self.embed_dim;
        let blocks = (0..self.depth)
            .map(|_| Block::new(d, self.heads, self.mlp_ratio, device))
            .collect();
        let decoder_blocks = (0..self.decoder_depth)
            .map(|_| Block::new(self.decoder_dim, self.decoder_heads, self.mlp_ratio, device))
            .collect();
        let grid = self.grid();
        let pos = sincos_2d(d, grid, true);
        let dec_pos = sincos_2d(self.decoder_dim, grid, true);
        let n = self.num_patches() + 1;
        let token = |dim: usize| {
            Param::from_tensor(Tensor::<3>::random(
                [1, 1, dim],
                Distribution::Normal(0.0, 0.02),
                device,
            ))
        };
        Ok(Vit {
            patch_embed: Conv2dConfig::new([self.in_channels, d], [self.patch, self.patch])
                .with_stride([self.patch, self.patch])
                .init(device),
            cls_token: token(d),
            pos_embed: Tensor::from_data(TensorData::new(pos, [1, n, d]), device),
            blocks,
            norm: LayerNormConfig::new(d).with_epsilon(LN_EPS).init(device),
            decoder_embed: LinearConfig::new(d, self.decoder_dim).init(device),
            mask_token: token(self.decoder_dim),
            decoder_pos_embed: Tensor::from_data(
                TensorData::new(dec_pos, [1, n, self.decoder_dim]),
                device,
            ),
            decoder_blocks,
            decoder_norm: LayerNormConfig::new(self.decoder_dim)
                .with_epsilon(LN_EPS)
                .init(device),
            decoder_pred: LinearConfig::new(
                self.decoder_dim,
                self.patch * self.patch * self.out_channels,
            )
            .init(device),
            patch: self.patch,
            grid,
            out_channels: self.out_channels,
            dropout: self.dropout,
        })
    }
}

/// 1-D sin-cos embedding of positions `pos` into `dim` values, as MAE's
/// `get_1d_sincos_pos_embed_from_grid`: `omega_i = 1 / 10000^(2i/dim)`,
/// first half `sin(pos * omega)`, second half `cos(pos * omega)`.
fn sincos_1d(dim: usize, pos: f64) -> Vec<f64> {
    let half = dim / 2;
    let omega = |i: usize| 1.0 / 10000f64.powf(i as f64 / half as f64);
    let mut v: Vec<f64> = (0..half).map(|i| (pos * omega(i)).sin()).collect();
    v.extend((0..half).map(|i| (pos * omega(i)).cos()));
    v
}

/// MAE's fixed 2-D sin-cos positional embedding for a `grid x grid` patch
/// grid: half the channels encode the column (MAE's `grid[0]`, from
/// `meshgrid(grid_w, grid_h)`), half the row; with `cls`, a zero row for
/// the class token comes first. Row-major `[grid*grid (+1), dim]`.
pub fn sincos_2d(dim: usize, grid: usize, cls: bool) -> Vec<f32> {
    let mut out = Vec::with_capacity((grid * grid + cls as usize) * dim);
    if cls {
        out.extend(std::iter::repeat_n(0.0, dim));
    }
    for row in 0..grid {
        for col in 0..grid {
            out.extend(sincos_1d(dim / 2, col as f64).iter().map(|&v| v as f32));
            out.extend(sincos_1d(dim / 2, row as f64).iter().map(|&v| v as f32));
        }
    }
    out
}

/// Multi-head self-attention with a fused qkv projection (with bias).
#[derive(Module, Debug)]
pub struct SelfAttention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
}

impl SelfAttention {
    fn new(dim: usize, heads: usize, device: &Device) -> Self {
        Self {
            qkv: LinearConfig::new(dim, 3 * dim).init(device),
            proj: LinearConfig::new(dim, dim).init(device),
            heads,
        }
    }

    /// `x + attention(x_norm)`: the fused projection, `[B, N, 3D]`, viewed
    /// as q, k and v of each head (MAE's `reshape(B, N, 3, heads, D /
    /// heads)`; the attention op reads the heads in place and returns them
    /// merged), then `proj` with its bias added in the residual pass.
    fn forward_residual(&self, x: Tensor<3>, x_norm: Tensor<3>, dropout: f64) -> Tensor<3> {
        let [b, n, d] = x_norm.dims();
        let qkv = apply_linear(&self.qkv, x_norm).reshape([b, n, 3, self.heads, d / self.heads]);
        let heads = attention(qkv).reshape([b, n, d]);
        with_bias_in_residual(&self.proj, x, drop(heads, dropout))
    }
}

/// Dropout with probability `p` while training: burn's, which passes the
/// input through on a device without autodiff (validation, prediction).
/// Built per call so that the module, and its checkpoints, stay as they were.
fn drop(x: Tensor<3>, p: f64) -> Tensor<3> {
    if p == 0.0 {
        return x;
    }
    DropoutConfig::new(p).init().forward(x)
}

/// `x + linear(h)`, the layer's bias added in the residual pass instead of
/// a pass of its own.
fn with_bias_in_residual(layer: &Linear, x: Tensor<3>, h: Tensor<3>) -> Tensor<3> {
    let y = linear_layer(h, layer.weight.val(), None);
    match &layer.bias {
        Some(bias) => residual_add(x, y, bias.val()),
        None => x + y,
    }
}

/// Pre-norm Transformer block: `x + attn(norm(x))`, then `x + mlp(norm(x))`.
#[derive(Module, Debug)]
pub struct Block {
    norm1: LayerNorm,
    attn: SelfAttention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Block {
    fn new(dim: usize, heads: usize, mlp_ratio: f64, device: &Device) -> Self {
        let hidden = (dim as f64 * mlp_ratio).round() as usize;
        Self {
            norm1: LayerNormConfig::new(dim).with_epsilon(LN_EPS).init(device),
            attn: SelfAttention::new(dim, heads, device),
            norm2: LayerNormConfig::new(dim).with_epsilon(LN_EPS).init(device),
            fc1: LinearConfig::new(dim, hidden).init(device),
            fc2: LinearConfig::new(hidden, dim).init(device),
        }
    }

    fn forward(&self, x: Tensor<3>, dropout: f64) -> Tensor<3> {
        let x_norm = layer_norm(&self.norm1, x.clone(), LN_EPS);
        let x = self.attn.forward_residual(x, x_norm, dropout);
        // fc1's bias goes into the GELU pass, fc2's into the residual pass.
        let hidden = linear_layer(
            layer_norm(&self.norm2, x.clone(), LN_EPS),
            self.fc1.weight.val(),
            None,
        );
        let h = gelu(hidden, self.fc1.bias.as_ref().map(|b| b.val()));
        with_bias_in_residual(&self.fc2, x, drop(h, dropout))
    }
}

/// The semapp2 / MAE-semapp2 network.
#[derive(Module, Debug)]
pub struct Vit {
    patch_embed: Conv2d,
    cls_token: Param<Tensor<3>>,
    /// Fixed (not trained): a plain tensor is a constant of the module.
    pos_embed: Tensor<3>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    decoder_embed: Linear,
    mask_token: Param<Tensor<3>>,
    decoder_pos_embed: Tensor<3>,
    decoder_blocks: Vec<Block>,
    decoder_norm: LayerNorm,
    decoder_pred: Linear,
    patch: usize,
    grid: usize,
    out_channels: usize,
    /// A constant of the module (no tensor): checkpoints are unchanged.
    dropout: f64,
}

/// Which patches the encoder sees, for one batch.
#[derive(Debug, Clone, PartialEq)]
pub struct PatchMask {
    /// Per sample, the kept patch indices in shuffled order (length `keep`).
    pub keep: Vec<Vec<usize>>,
    /// Per sample, position of each patch in the shuffled order (MAE's `ids_restore`).
    pub restore: Vec<Vec<usize>>,
}

impl PatchMask {
    /// MAE's random masking: shuffle each sample's patches by sorting
    /// uniform noise and keep the first `round(L * (1 - ratio))`.
    pub fn random(batch: usize, patches: usize, ratio: f64, rng: &mut ChaCha8Rng) -> Self {
        let keep_len = ((patches as f64) * (1.0 - ratio))
            .round()
            .clamp(1.0, patches as f64) as usize;
        let mut keep = Vec::with_capacity(batch);
        let mut restore = Vec::with_capacity(batch);
        for _ in 0..batch {
            let noise: Vec<f64> = (0..patches).map(|_| rng.random::<f64>()).collect();
            let mut shuffle: Vec<usize> = (0..patches).collect();
            shuffle.sort_by(|&a, &b| noise[a].total_cmp(&noise[b]));
            let mut r = vec![0usize; patches];
            for (pos, &p) in shuffle.iter().enumerate() {
                r[p] = pos;
            }
            keep.push(shuffle[..keep_len].to_vec());
            restore.push(r);
        }
        Self { keep, restore }
    }

    pub fn keep_len(&self) -> usize {
        self.keep.first().map_or(0, Vec::len)
    }
}

fn index_tensor(rows: &[Vec<usize>], dim: usize, device: &Device) -> Tensor<3, Int> {
    let b = rows.len();
    let n = rows.first().map_or(0, Vec::len);
    let data: Vec<i64> = rows
        .iter()
        .flat_map(|r| r.iter().flat_map(|&i| std::iter::repeat_n(i as i64, dim)))
        .collect();
    Tensor::from_data(TensorData::new(data, [b, n, dim]), device)
}

impl Vit {
    /// `[B, C, H, W] -> [B, L, p*p*C]`, patches row-major, each patch `(p, p, C)`
    /// flattened as MAE's `patchify` (`nchpwq -> nhwpqc`).
    pub fn patchify(&self, x: Tensor<4>) -> Tensor<3> {
        patchify(x, self.patch)
    }

    pub fn unpatchify(&self, x: Tensor<3>) -> Tensor<4> {
        unpatchify(x, self.patch, self.grid, self.out_channels)
    }

    /// The patch-embedding convolution (kernel = stride = patch) as the
    /// product it is: each patch's `C * p * p` values, in the kernel's
    /// `(C, kh, kw)` order, times the kernel reshaped to `[C * p * p, D]`.
    /// The same numbers as `self.patch_embed.forward` (up to summation
    /// order), but one large matrix product on every backend instead of a
    /// strided convolution and its weight-gradient convolution; the module
    /// keeps its `Conv2d`, so checkpoints are unchanged. `[B, L, D]`.
    fn embed_patches(&self, x: Tensor<4>) -> Tensor<3> {
        let [b, c, h, w] = x.dims();
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        let rows = x
            .reshape([b, c, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b, gh * gw, c * p * p]);
        let kernel = self.patch_embed.weight.val(); // [D, C, p, p]
        let d = kernel.dims()[0];
        let weight = kernel.reshape([d, c * p * p]).transpose();
        let bias = self.patch_embed.bias.as_ref().map(|b| b.val());
        linear_layer(rows, weight, bias)
    }

    fn encode(&self, x: Tensor<4>, mask: Option<&PatchMask>) -> Tensor<3> {
        let device = x.device();
        let x = self.embed_patches(x); // [B, L, D]
        let [b, l, d] = x.dims();
        let pos = self.pos_embed.clone();
        let x = x + pos.clone().narrow(1, 1, l);
        let x = match mask {
            Some(m) => x.gather(1, index_tensor(&m.keep, d, &device)),
            None => x,
        };
        let cls = self.cls_token.val() + pos.narrow(1, 0, 1);
        let mut x = Tensor::cat(vec![cls.expand([b, 1, d]), x], 1);
        for blk in &self.blocks {
            x = blk.forward(x, self.dropout);
        }
        layer_norm(&self.norm, x, LN_EPS)
    }

    fn decode(&self, latent: Tensor<3>, mask: Option<&PatchMask>) -> Tensor<3> {
        let device = latent.device();
        let x = apply_linear(&self.decoder_embed, latent); // [B, 1+keep, Dd]
        let [b, n, dd] = x.dims();
        let l = self.grid * self.grid;
        let x = match mask {
            Some(m) => {
                let tokens = x.clone().narrow(1, 1, n - 1);
                let missing = l - (n - 1);
                let filled = if missing > 0 {
                    Tensor::cat(
                        vec![tokens, self.mask_token.val().expand([b, missing, dd])],
                        1,
                    )
                } else {
                    tokens
                };
                let unshuffled = filled.gather(1, index_tensor(&m.restore, dd, &device));
                Tensor::cat(vec![x.narrow(1, 0, 1), unshuffled], 1)
            }
            None => x,
        };
        let mut x = x + self.decoder_pos_embed.clone();
        for blk in &self.decoder_blocks {
            x = blk.forward(x, self.dropout);
        }
        let x = apply_linear(
            &self.decoder_pred,
            layer_norm(&self.decoder_norm, x, LN_EPS),
        );
        x.narrow(1, 1, l)
    }

    /// Prediction in [0, 1] for `[B, C, H, W]` crops, `[B, out, H, W]`.
    /// `mask` hides patches from the encoder (MAE training; `None` = semapp2).
    pub fn forward(&self, x: Tensor<4>, mask: Option<&PatchMask>) -> Tensor<4> {
        let latent = self.encode(x, mask);
        sigmoid(self.unpatchify(self.decode(latent, mask)))
    }

    /// The sigmoid's argument of [`Vit::forward`], `[B, out, H, W]`: a
    /// log-intensity head for the Poisson objective.
    pub fn log_intensity(&self, x: Tensor<4>, mask: Option<&PatchMask>) -> Tensor<4> {
        let latent = self.encode(x, mask);
        self.unpatchify(self.decode(latent, mask))
    }

    /// The same network with its last layer (the decoder's prediction head)
    /// set to zero: its log-intensity is 0 everywhere until trained.
    pub fn zero_head(mut self) -> Self {
        // A new value loses the autodiff leaf flag; the parameter keeps it.
        let zero = |p: Param<Tensor<1>>| p.map(|t| t.zeros_like()).set_require_grad(true);
        self.decoder_pred.weight = self
            .decoder_pred
            .weight
            .map(|t| t.zeros_like())
            .set_require_grad(true);
        self.decoder_pred.bias = self.decoder_pred.bias.map(zero);
        self
    }

    pub fn num_patches(&self) -> usize {
        self.grid * self.grid
    }
}

/// See [`Vit::patchify`].
pub fn patchify(x: Tensor<4>, p: usize) -> Tensor<3> {
    let [b, c, h, w] = x.dims();
    let (gh, gw) = (h / p, w / p);
    x.reshape([b, c, gh, p, gw, p])
        .permute([0, 2, 4, 3, 5, 1])
        .reshape([b, gh * gw, p * p * c])
}

/// Inverse of [`patchify`] for a square `grid x grid` patch grid with `c` channels.
pub fn unpatchify(x: Tensor<3>, p: usize, grid: usize, c: usize) -> Tensor<4> {
    let [b, _, _] = x.dims();
    x.reshape([b, grid, grid, p, p, c])
        .permute([0, 5, 1, 3, 2, 4])
        .reshape([b, c, grid * p, grid * p])
}

/// A seeded generator for masks (kept apart from the backend's RNG so masks
/// are the same on every backend).
pub fn mask_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x6d61_736b)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `embed_patches` is the patch-embedding convolution: same output and
    /// same kernel and bias gradients as `Conv2d::forward` (non-square
    /// input, several channels, on the autodiff backend).
    #[test]
    fn patch_embedding_is_the_convolution() {
        let device = Device::flex().autodiff();
        let cfg = VitConfig::preset(VitPreset::Tiny, 3, 1, 16, 4);
        let net = cfg.init(&device).unwrap();
        let x = Tensor::<4>::random([2, 3, 16, 12], Distribution::Uniform(-1.0, 1.0), &device);
        let ours = net.embed_patches(x.clone()); // [B, L, D]
        let conv = net.patch_embed.forward(x); // [B, D, 4, 3]
        let [b, d, gh, gw] = conv.dims();
        let conv = conv.reshape([b, d, gh * gw]).swap_dims(1, 2);
        let diff = (ours.clone() - conv.clone())
            .abs()
            .max()
            .into_scalar::<f32>();
        assert!(diff < 1e-5, "forward differs by {diff}");

        // A fixed, non-uniform upstream gradient through both.
        let g = Tensor::<3>::random(ours.dims(), Distribution::Uniform(-1.0, 1.0), &device);
        let grads_ours = (ours * g.clone()).sum().backward();
        let grads_conv = (conv * g).sum().backward();
        let weight = &net.patch_embed.weight;
        let bias = net.patch_embed.bias.as_ref().unwrap();
        for (name, a, b) in [
            (
                "kernel",
                weight.grad(&grads_ours).unwrap().flatten::<1>(0, 3),
                weight.grad(&grads_conv).unwrap().flatten::<1>(0, 3),
            ),
            (
                "bias",
                bias.grad(&grads_ours).unwrap(),
                bias.grad(&grads_conv).unwrap(),
            ),
        ] {
            let diff = (a - b).abs().max().into_scalar::<f32>();
            assert!(diff < 1e-4, "{name} gradient differs by {diff}");
        }
    }
}
