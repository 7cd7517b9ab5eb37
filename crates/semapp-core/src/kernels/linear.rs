//! Linear layers as one matrix product over all rows.
//!
//! burn's `linear` folds a batch `[b, n, in]` into `[b n, in]` rows only
//! when the per-sample rows tile badly and the folded output is closer to
//! square; otherwise (semapp2's `proj` and `fc2`, the decoder's embedding,
//! `proj`, `fc2` and head, the patch embedding) it runs `b` products against
//! the broadcast weight, and autodiff differentiates them as such: `b` weight
//! gradients with an inner dimension of one sample's 65 tokens, written out
//! (`[32, 768, 192]`, 19 MB, for each `fc2`) and then summed over the batch
//! on one thread (docs/performance.md). [`linear_layer`] always
//! folds the rows, so each weight gradient is one product over all rows.

use burn::prelude::*;
use burn::tensor::module::linear;

/// `x W + b` of `x` (`[..., in]`), `W` (`[in, out]`), `b` (`[out]`): burn's
/// `linear` on `x`'s rows as one `[rows, in]` matrix.
pub fn linear_layer<const D: usize>(
    x: Tensor<D>,
    weight: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<D> {
    let mut dims = x.dims();
    let (d_in, d_out) = (dims[D - 1], weight.dims()[1]);
    let rows = dims[..D - 1].iter().product::<usize>();
    let y = linear(x.reshape([rows, d_in]), weight, bias);
    dims[D - 1] = d_out;
    y.reshape(dims)
}

/// [`linear_layer`] with a burn `Linear` module's parameters.
pub fn apply_linear<const D: usize>(layer: &burn::nn::Linear, x: Tensor<D>) -> Tensor<D> {
    linear_layer(x, layer.weight.val(), layer.bias.as_ref().map(|b| b.val()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// Forward and all three gradients as burn's `linear`, for a batch burn
    /// keeps batched (64 rows per sample, a multiple of its row tile) and
    /// one it folds itself (3 x 37 rows, outputs wider than the rows).
    #[test]
    fn folded_linear_matches_burns_forward_and_gradients() {
        let device = Device::flex().autodiff();
        let normal = Distribution::Normal(0.0, 1.0);
        for (batch, rows, d_in, d_out) in [(2, 64, 11, 13), (3, 37, 5, 90)] {
            let x = Tensor::<3>::random([batch, rows, d_in], normal, &device).require_grad();
            let w = Tensor::<2>::random([d_in, d_out], normal, &device).require_grad();
            let b = Tensor::<1>::random([d_out], normal, &device).require_grad();
            let ours = linear_layer(x.clone(), w.clone(), Some(b.clone()));
            let theirs = linear(x.clone(), w.clone(), Some(b.clone()));
            assert_eq!(ours.dims(), [batch, rows, d_out]);
            let diff = (ours.clone() - theirs.clone())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(diff < 1e-5, "forward differs by {diff}");
            let up = Tensor::<3>::random([batch, rows, d_out], normal, &device);
            let g1 = (ours * up.clone()).sum().backward();
            let g2 = (theirs * up).sum().backward();
            let max_diff = |a: Tensor<3>, b: Tensor<3>| (a - b).abs().max().into_scalar::<f32>();
            let dx = max_diff(x.grad(&g1).unwrap(), x.grad(&g2).unwrap());
            assert!(dx < 1e-5, "input gradient differs by {dx}");
            let dw = (w.grad(&g1).unwrap() - w.grad(&g2).unwrap()).abs().max();
            let dw = dw.into_scalar::<f32>();
            assert!(dw < 1e-4, "weight gradient differs by {dw}");
            let db = (b.grad(&g1).unwrap() - b.grad(&g2).unwrap()).abs().max();
            let db = db.into_scalar::<f32>();
            assert!(db < 1e-4, "bias gradient differs by {db}");
        }
    }

    #[test]
    fn linear_layer_by_hand() {
        // [1, 2] rows (1, 2) and (3, 4) times [[1, 0, 1], [0, 1, 1]] plus
        // (10, 20, 30): (11, 22, 33) and (13, 24, 37).
        let device = Device::flex();
        let x = Tensor::<3>::from_floats([[[1.0, 2.0], [3.0, 4.0]]], &device);
        let w = Tensor::<2>::from_floats([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]], &device);
        let b = Tensor::<1>::from_floats([10.0, 20.0, 30.0], &device);
        let y = linear_layer(x, w, Some(b));
        assert_eq!(
            y.into_data().try_to_vec::<f32>().unwrap(),
            vec![11.0, 22.0, 33.0, 13.0, 24.0, 37.0]
        );
    }
}
