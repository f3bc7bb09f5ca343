//! The prior Transformer over code sequences (ALGORITHM §3): p(z₀ | s), p(z₁ | z₀, s).

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::{ModelConfig, TokenShape};
use crate::transformer::{layer_norm, linear, positions, KvCache, Stack};

#[derive(Debug)]
pub struct Prior {
    pub config: ModelConfig,
    pub shape: TokenShape,
    /// [K, E] code embeddings.
    tok_emb: Tensor,
    pos_emb: Tensor,
    state_emb: nn::Linear,
    blocks: Stack,
    ln: nn::LayerNorm,
    head: nn::Linear,
}

impl Prior {
    pub fn new(path: &nn::Path, shape: TokenShape, config: &ModelConfig) -> Self {
        let (e, k) = (config.width, config.codebook_size);
        Self {
            config: config.clone(),
            shape,
            tok_emb: path.var(
                "tok_emb",
                &[k as i64, e as i64],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            pos_emb: positions(path.clone(), shape.tokens_per_window, e),
            state_emb: linear(path / "state_emb", shape.obs_dim, e, true),
            blocks: Stack::new(
                path / "blocks",
                config.prior_layers,
                e,
                config.heads,
                config.dropout,
            ),
            ln: layer_norm(path / "ln", e),
            head: linear(path / "head", e, k, false),
        }
    }

    /// Logits [B, t+1, K] for codes [B, t] (t may be 0: pass `None`) and states [B, O].
    /// Position 0 is a zero start slot; the state embedding is added to every position.
    pub fn logits(&self, codes: Option<&Tensor>, state: &Tensor, train: bool) -> Tensor {
        let b = state.size()[0];
        let e = self.config.width as i64;
        let start = Tensor::zeros([b, 1, e], (Kind::Float, state.device()));
        let seq = match codes {
            Some(c) if c.size()[1] > 0 => {
                let emb =
                    self.tok_emb
                        .index_select(0, &c.reshape([-1]))
                        .reshape([b, c.size()[1], e]);
                Tensor::cat(&[start, emb], 1)
            }
            _ => start,
        };
        let t = seq.size()[1];
        let h = (seq + self.pos_emb.narrow(0, 0, t) + self.state_emb.forward(state).unsqueeze(1))
            .dropout(self.config.dropout, train);
        self.head
            .forward(&self.ln.forward(&self.blocks.forward(&h, train)))
    }

    /// Position 0 alone (inference): logits of p(z | s) [B, K] and the cache to extend it.
    pub fn first(&self, state: &Tensor) -> (Tensor, KvCache) {
        let b = state.size()[0];
        let h = self
            .pos_emb
            .narrow(0, 0, 1)
            .unsqueeze(0)
            .expand([b, 1, -1], false)
            + self.state_emb.forward(state).unsqueeze(1);
        let (out, cache) = self.blocks.step(&h, None);
        (
            self.head.forward(&self.ln.forward(&out)).squeeze_dim(1),
            cache,
        )
    }

    /// Position 1 given cached position 0 (inference): logits of p(z' | z, s) [B, K] for codes
    /// z [B] and states [B, O]; `cache` rows must match.
    pub fn second(&self, codes: &Tensor, state: &Tensor, cache: &KvCache) -> Tensor {
        let emb = self.tok_emb.index_select(0, codes).unsqueeze(1);
        let h = emb
            + self.pos_emb.narrow(0, 1, 1).unsqueeze(0)
            + self.state_emb.forward(state).unsqueeze(1);
        let (out, _) = self.blocks.step(&h, Some(cache));
        self.head.forward(&self.ln.forward(&out)).squeeze_dim(1)
    }

    /// Cross-entropy of the codes [B, T] of training windows given their start states [B, O].
    pub fn loss(&self, codes: &Tensor, state: &Tensor, train: bool) -> Tensor {
        let t = codes.size()[1];
        let logits = self.logits(Some(&codes.narrow(1, 0, t - 1)), state, train);
        let k = self.config.codebook_size as i64;
        logits
            .reshape([-1, k])
            .cross_entropy_for_logits(&codes.reshape([-1]))
    }
}
