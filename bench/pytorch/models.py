"""PyTorch reference implementations of semapp's networks, layer for layer.

These mirror `crates/semapp-core/src/models/{vit,densenet}.rs` so that the same
weights give the same outputs (see `parity.py`). The ViT's module and
parameter names are those of MAE's `models_mae.py` (`patch_embed.proj`,
`blocks.N.mlp.fc1`, ...), so `semapp weights export` files load with
`load_state_dict`; the CNN's follow the Rust field names. The differences
from burn's own parameter storage, undone by `load_burn_params` (and by
`semapp weights export`), are:

* burn's `Linear.weight` is `[d_in, d_out]` (PyTorch: `[d_out, d_in]`),
* burn's norms call their affine parameters `gamma` / `beta`
  (PyTorch: `weight` / `bias`),
* burn's ViT holds the patch convolution and the MLP layers directly
  (`patch_embed`, `blocks.N.fc1`).

semapp2 (ViT, MAE layout):
  conv patch embedding (kernel = stride = patch, bias), fixed 2-D sin-cos
  positional embeddings (class-token row zero), class token, pre-norm blocks
  (LayerNorm eps 1e-6, fused qkv with bias, softmax(q k^T / sqrt(hd)) v,
  exact erf GELU MLP of ratio 4), final norm, decoder embedding, decoder
  positional embeddings, decoder blocks, decoder norm, linear head to
  patch^2 x out values, class token dropped, unpatchify, sigmoid.

semapp (CNN-31 FC-DenseNet):
  1x1 conv to 8; dense blocks of 5 layers of BN(eps 1e-5) -> 3x3 conv (growth
  12, pad 1) -> ReLU -> dropout(0.349), each layer's output concatenated to
  its input; transition down = 1x1 conv -> dropout -> 2x2 max-pool (its BN
  exists but is unused when pre_activation is false, as in the Rust code);
  bottleneck of 5; transition up = ConvTranspose2d(3, stride 2, pad 1,
  output_padding 1) of the previous block's new maps, concatenated with the
  skip ([up, skip] order); 1x1 head to 2 channels per target, softmax over
  each pair, channel 0 of each pair is the prediction.
"""

import re

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

VIT_PRESETS = {
    # (width, depth, heads, decoder width, decoder depth, decoder heads, mlp ratio)
    "tiny": (192, 6, 3, 128, 2, 4, 4.0),
    "small": (384, 12, 6, 512, 8, 16, 4.0),
    "base": (768, 12, 12, 512, 8, 16, 4.0),
}


def sincos_1d(dim, pos):
    half = dim // 2
    omega = 1.0 / 10000.0 ** (np.arange(half, dtype=np.float64) / half)
    out = pos * omega
    return np.concatenate([np.sin(out), np.cos(out)])


def sincos_2d(dim, grid, cls=True):
    """MAE's 2-D sin-cos embedding: first half of the channels encodes the
    column, second half the row; a zero row for the class token first."""
    rows = []
    if cls:
        rows.append(np.zeros(dim))
    for r in range(grid):
        for c in range(grid):
            rows.append(np.concatenate([sincos_1d(dim // 2, c), sincos_1d(dim // 2, r)]))
    return np.stack(rows).astype(np.float32)


class SelfAttention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        b, n, d = x.shape
        hd = d // self.heads
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class PatchEmbed(nn.Module):
    def __init__(self, in_channels, dim, patch):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, patch, stride=patch)

    def forward(self, x):
        return self.proj(x)


class Block(nn.Module):
    def __init__(self, dim, heads, mlp_ratio):
        super().__init__()
        hidden = int(round(dim * mlp_ratio))
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class Vit(nn.Module):
    def __init__(self, preset="tiny", in_channels=13, out_channels=1, img_size=64, patch=8):
        super().__init__()
        d, depth, heads, dd, ddepth, dheads, mlp = VIT_PRESETS[preset]
        self.patch = patch
        self.grid = img_size // patch
        self.out_channels = out_channels
        self.patch_embed = PatchEmbed(in_channels, d, patch)
        self.cls_token = nn.Parameter(torch.randn(1, 1, d) * 0.02)
        self.register_buffer("pos_embed", torch.from_numpy(sincos_2d(d, self.grid))[None])
        self.blocks = nn.ModuleList([Block(d, heads, mlp) for _ in range(depth)])
        self.norm = nn.LayerNorm(d, eps=1e-6)
        self.decoder_embed = nn.Linear(d, dd)
        self.mask_token = nn.Parameter(torch.randn(1, 1, dd) * 0.02)
        self.register_buffer(
            "decoder_pos_embed", torch.from_numpy(sincos_2d(dd, self.grid))[None]
        )
        self.decoder_blocks = nn.ModuleList([Block(dd, dheads, mlp) for _ in range(ddepth)])
        self.decoder_norm = nn.LayerNorm(dd, eps=1e-6)
        self.decoder_pred = nn.Linear(dd, patch * patch * out_channels)

    def unpatchify(self, x):
        b = x.shape[0]
        g, p, c = self.grid, self.patch, self.out_channels
        return x.reshape(b, g, g, p, p, c).permute(0, 5, 1, 3, 2, 4).reshape(b, c, g * p, g * p)

    def forward(self, x):
        x = self.patch_embed(x)  # [B, D, g, g]
        b, d = x.shape[:2]
        x = x.reshape(b, d, -1).transpose(1, 2)  # [B, L, D]
        x = x + self.pos_embed[:, 1:]
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(b, -1, -1)
        x = torch.cat([cls, x], dim=1)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        x = self.decoder_embed(x) + self.decoder_pos_embed
        for blk in self.decoder_blocks:
            x = blk(x)
        x = self.decoder_pred(self.decoder_norm(x))[:, 1:]
        return torch.sigmoid(self.unpatchify(x))


class DenseLayer(nn.Module):
    def __init__(self, c, growth, dropout):
        super().__init__()
        self.bn = nn.BatchNorm2d(c, eps=1e-5, momentum=0.1)
        self.conv = nn.Conv2d(c, growth, 3, padding=1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.dropout(F.relu(self.conv(self.bn(x))))


class DenseBlock(nn.Module):
    def __init__(self, c, n, growth, dropout):
        super().__init__()
        self.layers = nn.ModuleList([DenseLayer(c + i * growth, growth, dropout) for i in range(n)])

    def forward(self, x):
        new = []
        for layer in self.layers:
            y = layer(x)
            new.append(y)
            x = torch.cat([x, y], dim=1)
        return x, torch.cat(new, dim=1)


class TransitionDown(nn.Module):
    def __init__(self, c, dropout):
        super().__init__()
        self.bn = nn.BatchNorm2d(c)  # unused (pre_activation = false), kept for names
        self.conv = nn.Conv2d(c, c, 1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return F.max_pool2d(self.dropout(self.conv(x)), 2)


class DenseNet(nn.Module):
    """CNN-31: the authors' FC-DenseNet (BN-conv-ReLU layers)."""

    def __init__(self, in_channels=13, out_channels=1, first_filters=8, down_layers=(5, 5),
                 bottleneck_layers=5, growth=12, dropout=0.349):
        super().__init__()
        self.out_channels = out_channels
        self.first = nn.Conv2d(in_channels, first_filters, 1)
        c = first_filters
        self.down = nn.ModuleList()
        self.down_td = nn.ModuleList()
        skips = []
        for n in down_layers:
            self.down.append(DenseBlock(c, n, growth, dropout))
            c += n * growth
            skips.append(c)
            self.down_td.append(TransitionDown(c, dropout))
        self.bottleneck = DenseBlock(c, bottleneck_layers, growth, dropout)
        prev_new = bottleneck_layers * growth
        self.up_tu = nn.ModuleList()
        self.up = nn.ModuleList()
        for n, skip in zip(reversed(down_layers), reversed(skips)):
            self.up_tu.append(
                nn.ConvTranspose2d(prev_new, prev_new, 3, stride=2, padding=1, output_padding=1)
            )
            cc = prev_new + skip
            self.up.append(DenseBlock(cc, n, growth, dropout))
            c = cc + n * growth
            prev_new = n * growth
        self.head = nn.Conv2d(c, 2 * out_channels, 1)

    def forward(self, x):
        x = self.first(x)
        skips = []
        for block, td in zip(self.down, self.down_td):
            all_, _ = block(x)
            skips.append(all_)
            x = td(all_)
        all_, new = self.bottleneck(x)
        for tu, block in zip(self.up_tu, self.up):
            skip = skips.pop()
            all_, new = block(torch.cat([tu(new), skip], dim=1))
        logits = self.head(all_)
        b, _, h, w = logits.shape
        pairs = logits.reshape(b, self.out_channels, 2, h, w)
        return torch.softmax(pairs, dim=2)[:, :, 0]


def build(kind, preset):
    if kind == "semapp2":
        return Vit(preset)
    if kind == "semapp":
        return DenseNet()
    raise ValueError(kind)


def loss(kind, pred, target):
    """MSE for the ViTs, binary cross entropy (clamped at 1e-7) for the CNN, as
    `semapp_core::train::loss`."""
    if kind == "semapp":
        p = pred.clamp(1e-7, 1 - 1e-7)
        return -(target * p.log() + (1 - target) * (1 - p).log()).mean()
    return ((pred - target) ** 2).mean()


def torch_name(burn_name):
    """burn parameter path -> PyTorch state_dict key (MAE's names for the ViT)."""
    parts = burn_name.split(".")
    last = parts[-1]
    last = {"gamma": "weight", "beta": "bias"}.get(last, last)
    name = ".".join(parts[:-1] + [last])
    name = re.sub(r"^patch_embed\.(weight|bias)$", r"patch_embed.proj.\1", name)
    return re.sub(r"^(decoder_blocks|blocks)\.(\d+)\.(fc[12])\.", r"\1.\2.mlp.\3.", name)


def load_burn_params(model, tensors):
    """Loads `{burn path: np.ndarray}` into `model`; returns the keys used.

    Linear weights are transposed ([in, out] -> [out, in]); constants that
    PyTorch recomputes (positional embeddings) are checked, not loaded."""
    state = model.state_dict()
    modules = dict(model.named_modules())
    used = set()
    for name, value in tensors.items():
        key = torch_name(name)
        if key not in state:
            raise KeyError(f"{name} -> {key}: no such PyTorch parameter")
        owner = modules[".".join(key.split(".")[:-1])] if "." in key else model
        t = torch.from_numpy(np.ascontiguousarray(value))
        if isinstance(owner, nn.Linear) and key.endswith(".weight"):
            t = t.t()
        if tuple(t.shape) != tuple(state[key].shape):
            raise ValueError(f"{name}: shape {tuple(t.shape)} vs {tuple(state[key].shape)}")
        if key.endswith("pos_embed"):
            diff = (t - state[key]).abs().max().item()
            if diff > 1e-5:
                raise ValueError(f"{name}: sin-cos embedding differs by {diff}")
        state[key] = t.clone()
        used.add(key)
    missing = [
        k for k in state
        if k not in used and not k.endswith("num_batches_tracked") and not k.endswith("pos_embed")
    ]
    if missing:
        raise KeyError(f"parameters not in the export: {missing}")
    model.load_state_dict(state)
    return used


def load_safetensors(model, path):
    """Loads a `semapp weights export` file (or parity's `weights.safetensors`)
    with `load_state_dict`: every key must fit; only BatchNorm's
    `num_batches_tracked` (which burn does not keep) may be absent."""
    from safetensors.torch import load_file

    missing, unexpected = model.load_state_dict(load_file(str(path)), strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise KeyError(f"{path}: missing {missing}, unexpected {unexpected}")


def count_params(model):
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "Vit", "DenseNet", "build", "loss", "load_burn_params", "load_safetensors", "sincos_2d",
    "count_params",
]
