//! CPU kernels behind the networks: burn backend extensions that run the
//! ViT's hot operations (attention, GELU, LayerNorm, the residual add, the
//! linear layer's product) and the fused AdamW step in fewer passes over
//! memory on the flex backend, with burn's generic tensor code on every
//! other backend. Each kernel is a forward, its backward (an autodiff op),
//! and the CPU loops; `models` only calls them. Why each exists and what it
//! saves: `docs/performance.md`.

pub mod adamw;
pub mod attention;
mod extension;
pub mod gelu;
pub mod layer_norm;
pub mod linear;
pub mod residual;
