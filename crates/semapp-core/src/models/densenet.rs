//! semapp's baseline: a fully convolutional DenseNet ("Tiramisu", Jegou et
//! al. 2017), in the "CNN-31" size the semapp2 authors re-implemented from
//! Rudenko et al. 2021, and the Tiramisu FC-DenseNet56/67/103 sizes.
//!
//! Down path: first conv, then per level a dense block (each layer's output
//! concatenated to its input) and a transition down (1x1 conv, 2x2 max-pool);
//! a bottleneck block; up path: per level a transposed-conv transition up of
//! the previous block's new feature maps, concatenated with the skip, and a
//! dense block. Head: 1x1 conv to two channels per target and a softmax over
//! each pair, whose "occupied" channel is the prediction.

use burn::module::Param;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, Dropout, DropoutConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::activation::{relu, softmax};
use serde::{Deserialize, Serialize};

use super::ModelsError;

/// Architecture of an FC-DenseNet.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseNetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    /// Side of the first convolution's kernel (CNN-31: 1, Tiramisu: 3).
    pub first_kernel: usize,
    pub first_filters: usize,
    /// Layers of each down-path dense block (the up path mirrors them).
    pub down_layers: Vec<usize>,
    pub bottleneck_layers: usize,
    pub growth: usize,
    pub dropout: f64,
    /// Layer order: `true` BN-ReLU-conv (Tiramisu), `false` BN-conv-ReLU (the authors' CNN-31).
    pub pre_activation: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DenseNetPreset {
    Cnn31,
    FcDenseNet56,
    FcDenseNet67,
    FcDenseNet103,
}

impl DenseNetPreset {
    pub const ALL: [DenseNetPreset; 4] = [
        DenseNetPreset::Cnn31,
        DenseNetPreset::FcDenseNet56,
        DenseNetPreset::FcDenseNet67,
        DenseNetPreset::FcDenseNet103,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DenseNetPreset::Cnn31 => "cnn31",
            DenseNetPreset::FcDenseNet56 => "fcdensenet56",
            DenseNetPreset::FcDenseNet67 => "fcdensenet67",
            DenseNetPreset::FcDenseNet103 => "fcdensenet103",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }
}

impl DenseNetConfig {
    pub fn preset(p: DenseNetPreset, in_channels: usize, out_channels: usize) -> Self {
        let tiramisu = |layers: Vec<usize>, bottleneck, growth| Self {
            in_channels,
            out_channels,
            first_kernel: 3,
            first_filters: 48,
            down_layers: layers,
            bottleneck_layers: bottleneck,
            growth,
            dropout: 0.2,
            pre_activation: true,
        };
        match p {
            // 1 + 5 + 1 + 5 + 1 + 5 + 1 + 5 + 1 + 5 + 1 = 31 layers.
            DenseNetPreset::Cnn31 => Self {
                in_channels,
                out_channels,
                first_kernel: 1,
                first_filters: 8,
                down_layers: vec![5, 5],
                bottleneck_layers: 5,
                growth: 12,
                dropout: 0.349,
                pre_activation: false,
            },
            DenseNetPreset::FcDenseNet56 => tiramisu(vec![4; 5], 4, 12),
            DenseNetPreset::FcDenseNet67 => tiramisu(vec![5; 5], 5, 16),
            DenseNetPreset::FcDenseNet103 => tiramisu(vec![4, 5, 7, 10, 12], 15, 16),
        }
    }

    /// Crops must be divisible by this (one halving per level).
    pub fn divisor(&self) -> usize {
        1 << self.down_layers.len()
    }

    pub fn init(&self, device: &Device) -> Result<DenseNet, ModelsError> {
        if self.in_channels == 0 || self.out_channels == 0 || self.growth == 0 {
            return Err(ModelsError::Config(
                "a DenseNet needs input and output channels and a positive growth".into(),
            ));
        }
        let pad = self.first_kernel / 2;
        let first = Conv2dConfig::new(
            [self.in_channels, self.first_filters],
            [self.first_kernel, self.first_kernel],
        )
        .with_padding(PaddingConfig2d::Explicit(pad, pad, pad, pad))
        .init(device);
        let mut channels = self.first_filters;
        let mut down = Vec::new();
        let mut down_td = Vec::new();
        let mut skips = Vec::new();
        for &n in &self.down_layers {
            down.push(DenseBlock::new(channels, n, self, device));
            channels += n * self.growth;
            skips.push(channels);
            down_td.push(TransitionDown::new(channels, self, device));
        }
        let bottleneck = DenseBlock::new(channels, self.bottleneck_layers, self, device);
        let mut prev_new = self.bottleneck_layers * self.growth;
        let mut up_tu = Vec::new();
        let mut up = Vec::new();
        for (&n, &skip) in self.down_layers.iter().rev().zip(skips.iter().rev()) {
            up_tu.push(
                ConvTranspose2dConfig::new([prev_new, prev_new], [3, 3])
                    .with_stride([2, 2])
                    .with_padding([1, 1])
                    .with_padding_out([1, 1])
                    .init(device),
            );
            let c = prev_new + skip;
            up.push(DenseBlock::new(c, n, self, device));
            channels = c + n * self.growth;
            prev_new = n * self.growth;
        }
        let head = Conv2dConfig::new([channels, 2 * self.out_channels], [1, 1]).init(device);
        Ok(DenseNet {
            first,
            down,
            down_td,
            bottleneck,
            up_tu,
            up,
            head,
            out_channels: self.out_channels,
        })
    }
}

#[derive(Module, Debug)]
struct DenseLayer {
    bn: BatchNorm,
    conv: Conv2d,
    dropout: Dropout,
    pre_activation: bool,
}

impl DenseLayer {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = self.bn.forward(x);
        let x = if self.pre_activation {
            self.conv.forward(relu(x))
        } else {
            relu(self.conv.forward(x))
        };
        self.dropout.forward(x)
    }
}

#[derive(Module, Debug)]
struct DenseBlock {
    layers: Vec<DenseLayer>,
}

impl DenseBlock {
    fn new(in_c: usize, n: usize, cfg: &DenseNetConfig, device: &Device) -> Self {
        let layers = (0..n)
            .map(|i| DenseLayer {
                bn: BatchNormConfig::new(in_c + i * cfg.growth).init(device),
                conv: Conv2dConfig::new([in_c + i * cfg.growth, cfg.growth], [3, 3])
                    .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
                    .init(device),
                dropout: DropoutConfig::new(cfg.dropout).init(),
                pre_activation: cfg.pre_activation,
            })
            .collect();
        Self { layers }
    }

    /// (input and all new feature maps, the new feature maps only).
    fn forward(&self, x: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let mut all = x;
        let mut new = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let y = layer.forward(all.clone());
            new.push(y.clone());
            all = Tensor::cat(vec![all, y], 1);
        }
        (all, Tensor::cat(new, 1))
    }
}

#[derive(Module, Debug)]
struct TransitionDown {
    bn: BatchNorm,
    conv: Conv2d,
    dropout: Dropout,
    pool: MaxPool2d,
    pre_activation: bool,
}

impl TransitionDown {
    fn new(c: usize, cfg: &DenseNetConfig, device: &Device) -> Self {
        Self {
            bn: BatchNormConfig::new(c).init(device),
            conv: Conv2dConfig::new([c, c], [1, 1]).init(device),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            pool: MaxPool2dConfig::new([2, 2]).init(),
            pre_activation: cfg.pre_activation,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = if self.pre_activation {
            self.conv.forward(relu(self.bn.forward(x)))
        } else {
            self.conv.forward(x)
        };
        self.pool.forward(self.dropout.forward(x))
    }
}

/// The FC-DenseNet.
#[derive(Module, Debug)]
pub struct DenseNet {
    first: Conv2d,
    down: Vec<DenseBlock>,
    down_td: Vec<TransitionDown>,
    bottleneck: DenseBlock,
    up_tu: Vec<ConvTranspose2d>,
    up: Vec<DenseBlock>,
    head: Conv2d,
    out_channels: usize,
}

impl DenseNet {
    /// Two logits per target, `[B, 2*out, H, W]` (channel `2t` = "occupied").
    pub fn logits(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = self.first.forward(x);
        let mut skips = Vec::with_capacity(self.down.len());
        for (block, td) in self.down.iter().zip(&self.down_td) {
            let (all, _) = block.forward(x);
            skips.push(all.clone());
            x = td.forward(all);
        }
        let (mut all, mut new) = self.bottleneck.forward(x);
        for (tu, block) in self.up_tu.iter().zip(&self.up) {
            let skip = skips.pop().unwrap_or_else(|| new.clone());
            let up = tu.forward(new);
            (all, new) = block.forward(Tensor::cat(vec![up, skip], 1));
        }
        self.head.forward(all)
    }

    /// The logit of "occupied" against "free" per target, `[B, out, H, W]`
    /// (what the softmax of [`DenseNet::forward`] turns into a
    /// probability): a log-intensity head for the Poisson objective.
    pub fn log_intensity(&self, x: Tensor<4>) -> Tensor<4> {
        let logits = self.logits(x);
        let [b, _, h, w] = logits.dims();
        let pairs = logits.reshape([b, self.out_channels, 2, h, w]);
        let occupied = pairs.clone().narrow(2, 0, 1);
        let free = pairs.narrow(2, 1, 1);
        (occupied - free).reshape([b, self.out_channels, h, w])
    }

    /// The same network with its 1x1 head set to zero (log-intensity 0
    /// everywhere until trained).
    pub fn zero_head(mut self) -> Self {
        // A new value loses the autodiff leaf flag; the parameter keeps it.
        let zero = |p: Param<Tensor<1>>| p.map(|t| t.zeros_like()).set_require_grad(true);
        self.head.weight = self
            .head
            .weight
            .map(|t| t.zeros_like())
            .set_require_grad(true);
        self.head.bias = self.head.bias.map(zero);
        self
    }

    /// Every batch norm's running statistics recomputed as the mean of their
    /// statistics over `batches` (inputs on the training device), computed
    /// with dropout off, as the network predicts. Dropout sits before batch
    /// norms and max-pools here, so the running averages of training
    /// describe inputs that prediction never shows them. Dropout and
    /// momentum are restored afterwards; the weights are unchanged.
    pub fn recalibrate_batch_norms(self, batches: &[Tensor<4>]) -> Self {
        if batches.is_empty() {
            return self;
        }
        let dropout = self.dropout_prob();
        let momentum = self.bn_momentum();
        // Without gradients no graph keeps the activations alive; the batch
        // norms still take their training path and update their statistics.
        let mut net = self.no_grad().map_norms(0.0, 1.0);
        for (k, x) in batches.iter().enumerate() {
            // Momentum 1/(k+1): after batch k the running value is the
            // mean of the k+1 batches' values.
            net = net.map_norms(0.0, 1.0 / (k + 1) as f64);
            let _ = net.logits(x.clone());
        }
        net.map_norms(dropout, momentum).set_require_grad(true)
    }

    fn dropout_prob(&self) -> f64 {
        self.bottleneck
            .layers
            .first()
            .map_or(0.0, |l| l.dropout.prob)
    }

    fn bn_momentum(&self) -> f64 {
        self.bottleneck
            .layers
            .first()
            .map_or(0.1, |l| l.bn.momentum)
    }

    /// Every dropout's probability set to `dropout`, every batch norm's momentum to `momentum`.
    pub(crate) fn map_norms(mut self, dropout: f64, momentum: f64) -> Self {
        let blocks = self
            .down
            .iter_mut()
            .chain(std::iter::once(&mut self.bottleneck))
            .chain(self.up.iter_mut());
        for layer in blocks.flat_map(|b| b.layers.iter_mut()) {
            layer.dropout.prob = dropout;
            layer.bn.momentum = momentum;
        }
        for td in &mut self.down_td {
            td.dropout.prob = dropout;
            td.bn.momentum = momentum;
        }
        self
    }

    /// Per-pixel probability of "occupied" for each target, `[B, out, H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let logits = self.logits(x);
        let [b, _, h, w] = logits.dims();
        let pairs = logits.reshape([b, self.out_channels, 2, h, w]);
        softmax(pairs, 2)
            .narrow(2, 0, 1)
            .reshape([b, self.out_channels, h, w])
    }
}
