//! The prior Transformer over code sequences (ALGORITHM §3): p(z₀ | s), p(z₁ | z₀, s).

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::{ModelConfig, TokenShape};
use crate::transformer::{dropout, layer_norm, linear, positions, Stack};

#[derive(Debug)]
pub struct Prior {
    pub config: ModelConfig,
    pub shape: TokenShape,
    /// [K, E] code embeddings.
    pub(crate) tok_emb: Tensor,
    pub(crate) pos_emb: Tensor,
    pub(crate) state_emb: nn::Linear,
    pub(crate) blocks: Stack,
    pub(crate) ln: nn::LayerNorm,
    pub(crate) head: nn::Linear,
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
        let h = dropout(
            &(seq + self.pos_emb.narrow(0, 0, t) + self.state_emb.forward(state).unsqueeze(1)),
            self.config.dropout,
            train,
        );
        self.head
            .forward(&self.ln.forward(&self.blocks.forward(&h, train)))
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
