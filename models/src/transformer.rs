//! The causal pre-LN GPT block shared by the encoder, decoder and prior (ALGORITHM §2).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Linear layers start at N(0, 0.02) with zero bias, as in the official models.
pub fn linear(path: nn::Path, input: usize, output: usize, bias: bool) -> nn::Linear {
    let cfg = nn::LinearConfig {
        ws_init: nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
        bs_init: if bias {
            Some(nn::Init::Const(0.0))
        } else {
            None
        },
        bias,
    };
    nn::linear(path, input as i64, output as i64, cfg)
}

/// Learned position table [max_len, width], starting at zero (official init).
pub fn positions(path: nn::Path, max_len: usize, width: usize) -> Tensor {
    path.zeros("pos_emb", &[max_len as i64, width as i64])
}

pub fn layer_norm(path: nn::Path, width: usize) -> nn::LayerNorm {
    nn::layer_norm(path, vec![width as i64], Default::default())
}

#[derive(Debug)]
pub struct Block {
    pub(crate) ln1: nn::LayerNorm,
    pub(crate) qkv: nn::Linear,
    pub(crate) proj: nn::Linear,
    pub(crate) ln2: nn::LayerNorm,
    pub(crate) fc: nn::Linear,
    pub(crate) out: nn::Linear,
    pub(crate) heads: i64,
    dropout: f64,
}

impl Block {
    pub fn new(path: nn::Path, width: usize, heads: usize, dropout: f64) -> Self {
        Self {
            ln1: layer_norm(&path / "ln1", width),
            qkv: linear(&path / "qkv", width, 3 * width, true),
            proj: linear(&path / "proj", width, width, true),
            ln2: layer_norm(&path / "ln2", width),
            fc: linear(&path / "fc", width, 4 * width, true),
            out: linear(&path / "out", 4 * width, width, true),
            heads: heads as i64,
            dropout,
        }
    }

    /// x: [B, T, E] → [B, T, E], causal over T.
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let size = x.size();
        let (b, t, e) = (size[0], size[1], size[2]);
        let h = self.ln1.forward(x);
        let qkv = self
            .qkv
            .forward(&h)
            .view([b, t, 3, self.heads, e / self.heads])
            .permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let att = causal_attention(&q, &k, &v, self.dropout, train)
            .transpose(1, 2)
            .contiguous()
            .view([b, t, e]);
        let x = x + dropout(&self.proj.forward(&att), self.dropout, train);
        let h = self.fc.forward(&self.ln2.forward(&x)).gelu("none");
        &x + dropout(&self.out.forward(&h), self.dropout, train)
    }
}

/// Causal attention of q, k, v [B, H, T, D], with dropout `p` on the attention weights when
/// training. libtorch's fused kernel takes no dropout on the CPU, so training writes the math out
/// (what libtorch's own fallback computes, with [`dropout`]'s mask); evaluation keeps the fused kernel.
pub fn causal_attention(q: &Tensor, k: &Tensor, v: &Tensor, p: f64, train: bool) -> Tensor {
    if !train || p == 0.0 {
        return Tensor::scaled_dot_product_attention::<Tensor>(
            q, k, v, None, 0.0, true, None, false,
        );
    }
    written_attention(q, k, v, p)
}

/// [`causal_attention`] as explicit tensor operations, dropout `p` on the weights (0: none).
fn written_attention(q: &Tensor, k: &Tensor, v: &Tensor, p: f64) -> Tensor {
    let t = q.size()[2];
    let scale = 1.0 / (q.size()[3] as f64).sqrt();
    let future = Tensor::ones([t, t], (Kind::Bool, q.device())).triu(1);
    // A window has a few tokens. Their T×T products are below the size at which libtorch's batched
    // matrix product leaves its scalar loop (400 multiply-adds), where broadcast elementwise
    // products are faster (VQ-VAE step, T = 2: 7% less time); longer sequences take the product.
    let few = t <= SHORT_SEQUENCE;
    let scores = if few {
        (q.unsqueeze(3) * k.unsqueeze(2)).sum_dim_intlist(-1, false, Kind::Float)
    } else {
        q.matmul(&k.transpose(-2, -1))
    };
    let weights = dropout(
        &(scores * scale)
            .masked_fill(&future, f64::NEG_INFINITY)
            .softmax(-1, Kind::Float),
        p,
        true,
    );
    if few {
        (weights.unsqueeze(-1) * v.unsqueeze(2)).sum_dim_intlist(3, false, Kind::Float)
    } else {
        weights.matmul(v)
    }
}

/// The longest sequence [`causal_attention`] computes by elementwise products when training.
const SHORT_SEQUENCE: i64 = 8;

/// Inverted dropout, as `Tensor::dropout`: each element is zeroed with probability `p` and the
/// rest are scaled by 1/(1 − p). The mask is drawn here by ChaCha8 from one seed taken from the
/// torch generator (so `tch::manual_seed` still fixes it): libtorch's CPU Bernoulli draws a 64-bit
/// number per element through a scalar loop (its vectorized MKL path is taken on Intel CPUs only):
/// about 7 ns an element on an AMD EPYC, where this mask took 6% off a VQ-VAE training step.
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Tensor {
    if !train || p == 0.0 {
        return x.shallow_clone();
    }
    debug_assert!(
        (0.0..1.0).contains(&p),
        "ModelConfig::validate bounds dropout"
    );
    let seed = Tensor::randint(i64::MAX, [1], (Kind::Int64, tch::Device::Cpu)).int64_value(&[0]);
    let mut rng = ChaCha8Rng::seed_from_u64(seed as u64);
    // Drop where a uniform 32-bit draw falls below p·2³².
    let below = (p * 4_294_967_296.0).round() as u64;
    let keep = (1.0 / (1.0 - p)) as f32;
    let mut draws = vec![0u32; x.numel()];
    rng.fill(draws.as_mut_slice());
    let mask: Vec<f32> = draws
        .iter()
        .map(|&d| if u64::from(d) < below { 0.0 } else { keep })
        .collect();
    x * Tensor::from_slice(&mask)
        .to_device(x.device())
        .view(x.size().as_slice())
}

/// A stack of blocks.
#[derive(Debug)]
pub struct Stack {
    pub(crate) blocks: Vec<Block>,
}

impl Stack {
    pub fn new(path: nn::Path, layers: usize, width: usize, heads: usize, dropout: f64) -> Self {
        Self {
            blocks: (0..layers)
                .map(|i| Block::new(&path / i, width, heads, dropout))
                .collect(),
        }
    }
    pub fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        self.blocks
            .iter()
            .fold(x.shallow_clone(), |h, b| b.forward(&h, train))
    }
}

/// FLOPs of the matrix products of one token through `layers` blocks of width `width`
/// (2 per multiply-add; qkv 3E², proj E², MLP 8E²). Attention over T ≤ a few tokens is negligible.
pub fn block_flops_per_token(layers: usize, width: usize) -> f64 {
    2.0 * layers as f64 * 12.0 * (width * width) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn written_attention_computes_what_the_fused_kernel_does_values_and_gradients() {
        tch::manual_seed(3);
        // T = 2 and 3 take the elementwise products, T = 12 the matrix product.
        for t in [2, 3, 12] {
            let shape = [5, 4, t, 8];
            let leaf =
                || Tensor::randn(shape, (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
            let (q, k, v) = (leaf(), leaf(), leaf());
            let fused = Tensor::scaled_dot_product_attention::<Tensor>(
                &q, &k, &v, None, 0.0, true, None, false,
            );
            let written = written_attention(&q, &k, &v, 0.0);
            assert!(
                fused.allclose(&written, 1e-5, 1e-5, false),
                "values differ at T = {t}"
            );
            let grads = |out: &Tensor| {
                let g = Tensor::run_backward(
                    &[(out * out).sum(Kind::Float)],
                    &[&q, &k, &v],
                    false,
                    false,
                );
                g.into_iter().map(|g| g.detach()).collect::<Vec<_>>()
            };
            for (a, b) in grads(&fused).iter().zip(grads(&written).iter()) {
                assert!(
                    a.allclose(b, 1e-4, 1e-5, false),
                    "gradients differ at T = {t}"
                );
            }
        }
    }

    #[test]
    fn dropout_zeroes_a_fraction_p_scales_the_rest_and_follows_the_torch_seed() {
        let x = Tensor::ones([1000, 1000], (Kind::Float, tch::Device::Cpu));
        tch::manual_seed(11);
        let a = dropout(&x, 0.1, true);
        let zeroed = a
            .eq(0.0)
            .to_kind(Kind::Float)
            .mean(Kind::Float)
            .double_value(&[]);
        // 10⁶ draws: the standard error of the fraction is 3·10⁻⁴.
        assert!((zeroed - 0.1).abs() < 1.5e-3, "zeroed {zeroed}");
        let kept = a.masked_select(&a.ne(0.0));
        assert!(kept.allclose(&kept.ones_like().g_mul_scalar(1.0 / 0.9), 1e-6, 1e-6, false));
        tch::manual_seed(11);
        assert!(
            dropout(&x, 0.1, true).equal(&a),
            "the same seed gave another mask"
        );
        assert!(
            !dropout(&x, 0.1, true).equal(&a),
            "the next draw repeated the mask"
        );
        assert!(
            dropout(&x, 0.1, false).equal(&x),
            "evaluation changed the input"
        );
    }
}
