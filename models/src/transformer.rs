//! The causal pre-LN GPT block shared by the encoder, decoder and prior (ALGORITHM §2).

use tch::nn::{self, Module};
use tch::Tensor;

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
        let p = if train { self.dropout } else { 0.0 };
        let att =
            Tensor::scaled_dot_product_attention::<Tensor>(&q, &k, &v, None, p, true, None, false);
        let att = att.transpose(1, 2).contiguous().view([b, t, e]);
        let x = x + self.proj.forward(&att).dropout(self.dropout, train);
        let h = self.fc.forward(&self.ln2.forward(&x)).gelu("none");
        &x + self.out.forward(&h).dropout(self.dropout, train)
    }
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
