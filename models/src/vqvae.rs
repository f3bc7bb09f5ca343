//! The state-conditioned VQ-VAE over state–macro-action tokens (ALGORITHM §2).

use tch::nn::{self, Module};
use tch::{Kind, Tensor};

use crate::config::{ModelConfig, TokenShape};
use crate::transformer::{dropout, layer_norm, linear, positions, Stack};

/// Which norm the alignment term ‖ze(x_mask) − ze(x)‖ uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Alignment {
    /// Squared L2 (mean squared error), as the paper's equation writes it.
    L2,
    /// Mean absolute error, as the official code computes it.
    L1,
}

/// Loss weights and codebook settings (ALGORITHM §2 defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VqLossConfig {
    pub action_weight: f64,
    pub return_weight: f64,
    pub state_weight: f64,
    pub first_action_weight: f64,
    pub commitment: f64,
    pub alignment: Alignment,
    pub ema_decay: f64,
    /// Laplace smoothing of the EMA counts.
    pub ema_epsilon: f64,
    /// A code whose EMA count falls below this is restarted at a random encoder output.
    pub dead_code_threshold: f64,
    /// The expectile τ the decoder's returns are fitted to: 0.5 is their mean (plain squared
    /// error, ALGORITHM §2); τ > 0.5 an upper expectile, the return of a macro at a state when the
    /// data's better continuations follow it (IQL's in-sample maximum). Codes are assigned without
    /// the return, so this changes what R̂ says of a macro, never which macro a code is. In a
    /// stochastic environment an expectile of sampled returns also fits their luck and so flatters
    /// risky macros: on currency 0.7 lost 11 points (`docs/support.md`).
    #[serde(default = "mean_expectile")]
    pub return_expectile: f64,
}

fn mean_expectile() -> f64 {
    0.5
}

/// u² weighted by 2·|τ − 1(u < 0)|, u = target − prediction: the expectile loss scaled so that
/// τ = 0.5 is exactly the plain square.
pub fn expectile_square(u: &Tensor, tau: f64) -> Tensor {
    let square = u.square();
    if tau == 0.5 {
        return square;
    }
    square * (u.gt(0.0).to_kind(Kind::Float) * (4.0 * tau - 2.0) + (2.0 - 2.0 * tau))
}

impl Default for VqLossConfig {
    fn default() -> Self {
        Self {
            action_weight: 5.0,
            return_weight: 0.3,
            state_weight: 0.3,
            first_action_weight: 0.3,
            commitment: 1.0,
            alignment: Alignment::L2,
            ema_decay: 0.99,
            ema_epsilon: 1e-5,
            dead_code_threshold: 1e-3,
            return_expectile: 0.5,
        }
    }
}

/// The EMA codebook. Buffers, not parameters: they move by the EMA rule, never by gradients.
#[derive(Debug)]
pub struct Codebook {
    /// [K, code_dim]
    pub embedding: Tensor,
    /// [K] decayed assignment counts.
    pub ema_count: Tensor,
    /// [K, code_dim] decayed sums of assigned (return-aware) encoder outputs.
    pub ema_w: Tensor,
}

impl Codebook {
    fn new(path: nn::Path, k: usize, code_dim: usize) -> Self {
        let dims = [k as i64, code_dim as i64];
        let embedding = path.zeros_no_train("embedding", &dims);
        let ema_count = path.ones_no_train("ema_count", &[k as i64]);
        let ema_w = path.zeros_no_train("ema_w", &dims);
        tch::no_grad(|| {
            // U(-1/K, 1/K), as the official codebook starts.
            let bound = 1.0 / k as f64;
            let init =
                Tensor::rand(dims, (Kind::Float, embedding.device())) * (2.0 * bound) - bound;
            embedding.shallow_clone().copy_(&init);
            ema_w.shallow_clone().copy_(&init);
        });
        Self {
            embedding,
            ema_count,
            ema_w,
        }
    }

    pub fn size(&self) -> i64 {
        self.embedding.size()[0]
    }

    /// Nearest code of each vector. ze: [.., code_dim] → [..] (int64).
    pub fn nearest(&self, ze: &Tensor) -> Tensor {
        let c = self.embedding.size()[1];
        let flat = ze.reshape([-1, c]);
        let dist: Tensor = flat
            .pow_tensor_scalar(2)
            .sum_dim_intlist(1, true, Kind::Float)
            - flat.matmul(&self.embedding.tr()) * 2.0
            + self
                .embedding
                .pow_tensor_scalar(2)
                .sum_dim_intlist(1, false, Kind::Float)
                .unsqueeze(0);
        let mut shape = ze.size();
        shape.pop();
        dist.argmin(1, false).reshape(shape)
    }

    /// Code vectors of indices: idx [..] → [.., code_dim].
    pub fn lookup(&self, idx: &Tensor) -> Tensor {
        let mut shape = idx.size();
        shape.push(self.embedding.size()[1]);
        self.embedding
            .index_select(0, &idx.reshape([-1]))
            .reshape(shape)
    }

    /// One EMA step toward the assigned encoder outputs `ze` ([M, code_dim], with indices
    /// `idx` [M]); returns the number of dead codes that were restarted.
    ///
    /// count ← d·count + (1−d)·n_k;  w ← d·w + (1−d)·Σ_{idx=k} ze;
    /// count̃ = (count + ε) / (Σcount + K·ε) · Σcount;  embedding = w / count̃.
    /// Codes with count < threshold restart at a random row of `ze` (count 1, w = that row).
    pub fn ema_update(&mut self, ze: &Tensor, idx: &Tensor, cfg: &VqLossConfig) -> i64 {
        tch::no_grad(|| {
            let k = self.size();
            let d = cfg.ema_decay;
            let onehot = idx.one_hot(k).to_kind(Kind::Float); // [M, K]
            let counts = onehot.sum_dim_intlist(0, false, Kind::Float);
            let sums = onehot.tr().matmul(ze);
            self.ema_count
                .copy_(&(&self.ema_count * d + counts * (1.0 - d)));
            self.ema_w.copy_(&(&self.ema_w * d + sums * (1.0 - d)));
            let total = self.ema_count.sum(Kind::Float);
            let smoothed = (&self.ema_count + cfg.ema_epsilon)
                / (&total + k as f64 * cfg.ema_epsilon)
                * &total;
            self.embedding.copy_(&(&self.ema_w / smoothed.unsqueeze(1)));

            let dead = self.ema_count.lt(cfg.dead_code_threshold);
            let n_dead = dead.sum(Kind::Int64).int64_value(&[]);
            if n_dead > 0 && ze.size()[0] > 0 {
                let dead_idx = dead.nonzero().squeeze_dim(1);
                let pick = Tensor::randint(ze.size()[0], [n_dead], (Kind::Int64, ze.device()));
                let fresh = ze.index_select(0, &pick);
                let _ = self.embedding.index_copy_(0, &dead_idx, &fresh);
                let _ = self.ema_w.index_copy_(0, &dead_idx, &fresh);
                let _ = self.ema_count.index_fill_(0, &dead_idx, 1.0);
            }
            n_dead
        })
    }
}

/// The VQ-VAE. Variable names (under its VarStore path) are part of the checkpoint format.
#[derive(Debug)]
pub struct VqVae {
    pub shape: TokenShape,
    pub config: ModelConfig,
    embed: nn::Linear,
    enc_pos: Tensor,
    encoder: Stack,
    cast: nn::Linear,
    pub codebook: Codebook,
    pub(crate) mix: nn::Linear,
    pub(crate) dec_pos: Tensor,
    pub(crate) decoder: Stack,
    pub(crate) ln: nn::LayerNorm,
    pub(crate) predict: nn::Linear,
}

/// Every term of the training loss, as tensors (scalars) so that `total` can be back-propagated.
pub struct VqLosses {
    /// The decoder's terms plus the alignment and the weighted commitment.
    pub total: Tensor,
    pub decoder: DecoderLosses,
    pub alignment: Tensor,
    pub commitment: Tensor,
    /// [B, T] chosen codes.
    pub codes: Tensor,
    pub restarted_codes: i64,
}

/// The decoder's loss terms ([`VqVae::decoder_losses`]); `total` is their weighted sum.
pub struct DecoderLosses {
    pub total: Tensor,
    pub reconstruction: Tensor,
    pub terminal: Tensor,
    pub returns: Tensor,
    pub next_state: Tensor,
    pub first_action: Tensor,
}

impl DecoderLosses {
    /// The terms by the names the metrics log them under, `total` first.
    pub fn named(&self) -> [(&'static str, &Tensor); 6] {
        [
            ("total", &self.total),
            ("reconstruction", &self.reconstruction),
            ("terminal", &self.terminal),
            ("returns", &self.returns),
            ("next_state", &self.next_state),
            ("first_action", &self.first_action),
        ]
    }

    /// The values of the terms named in `names`, in the order of [`Self::named`].
    pub fn values(&self, names: &[&str]) -> Vec<(&'static str, f64)> {
        self.named()
            .into_iter()
            .filter(|(name, _)| names.contains(name))
            .map(|(name, v)| (name, v.double_value(&[])))
            .collect()
    }
}

impl VqVae {
    pub fn new(path: &nn::Path, shape: TokenShape, config: &ModelConfig) -> Self {
        let (e, t) = (config.width, shape.tokens_per_window);
        Self {
            shape,
            config: config.clone(),
            embed: linear(path / "encoder" / "embed", shape.input_dim(), e, true),
            enc_pos: positions(path / "encoder", t, e),
            encoder: Stack::new(
                path / "encoder" / "blocks",
                config.encoder_layers,
                e,
                config.heads,
                config.dropout,
            ),
            cast: linear(path / "encoder" / "cast", e, config.code_dim, true),
            codebook: Codebook::new(path / "codebook", config.codebook_size, config.code_dim),
            mix: linear(
                path / "decoder" / "mix",
                shape.obs_dim + config.code_dim,
                e,
                true,
            ),
            dec_pos: positions(path / "decoder", t, e),
            decoder: Stack::new(
                path / "decoder" / "blocks",
                config.decoder_layers,
                e,
                config.heads,
                config.dropout,
            ),
            ln: layer_norm(path / "decoder" / "ln", e),
            predict: linear(path / "decoder" / "predict", e, shape.output_dim(), true),
        }
    }

    /// Encoder input of tokens [B, T, token_dim] and terminal flags [B, T]: [B, T, input_dim].
    fn input(tokens: &Tensor, terminal: &Tensor) -> Tensor {
        Tensor::cat(&[tokens.shallow_clone(), terminal.unsqueeze(-1)], -1)
    }

    /// The states windows start from (token 0's state): [B, O] of tokens [B, T, token_dim].
    pub fn start_states(&self, tokens: &Tensor) -> Tensor {
        let o = self.shape.obs_dim as i64;
        tokens.narrow(1, 0, 1).narrow(2, 1, o).squeeze_dim(1)
    }

    /// The same tokens with their return column set to 0 (the dataset mean, normalized).
    pub fn mask_returns(tokens: &Tensor) -> Tensor {
        let masked = tokens.copy();
        let _ = masked.narrow(-1, 0, 1).fill_(0.0);
        masked
    }

    /// Encoder: [B, T, input_dim] → ze [B, T, code_dim] (causal: ze_t depends on tokens ≤ t).
    pub fn encode(&self, input: &Tensor, train: bool) -> Tensor {
        let t = input.size()[1];
        let h = dropout(
            &(self.embed.forward(input) + self.enc_pos.narrow(0, 0, t)),
            self.config.dropout,
            train,
        );
        self.cast.forward(&self.encoder.forward(&h, train))
    }

    /// The codes of windows, from the return-masked path (what the prior is trained on).
    pub fn codes(&self, tokens: &Tensor, terminal: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let ze = self.encode(&Self::input(&Self::mask_returns(tokens), terminal), false);
            self.codebook.nearest(&ze)
        })
    }

    /// Decoder: state s [B, O] and code vectors zq [B, T', code_dim] → [B, T', output_dim]:
    /// `[R̂, ŝ (O, residual on s), â (L·A), p_terminal (sigmoid)]`.
    pub fn decode(&self, state: &Tensor, zq: &Tensor, train: bool) -> Tensor {
        let t = zq.size()[1];
        let o = self.shape.obs_dim as i64;
        let s = state.unsqueeze(1).expand([-1, t, -1], false);
        let h = self
            .mix
            .forward(&Tensor::cat(&[s.shallow_clone(), zq.shallow_clone()], -1))
            + self.dec_pos.narrow(0, 0, t);
        let out = self
            .predict
            .forward(&self.ln.forward(&self.decoder.forward(&h, train)));
        let d = self.shape.token_dim() as i64;
        let ret = out.narrow(-1, 0, 1);
        let states = out.narrow(-1, 1, o) + s;
        let actions = out.narrow(-1, 1 + o, d - 1 - o);
        let p_term = out.narrow(-1, d, 1).sigmoid();
        Tensor::cat(&[ret, states, actions, p_term], -1)
    }

    /// Decode code indices [B, T'] from states [B, O].
    pub fn decode_codes(&self, state: &Tensor, codes: &Tensor) -> Tensor {
        self.decode(state, &self.codebook.lookup(codes), false)
    }

    /// The decoder's loss terms for windows `tokens` [B, T, token_dim] (normalized) with terminal
    /// flags [B, T], decoded from their start states [B, O] and code vectors `zq` [B, T, code_dim]:
    /// what the VQ-VAE's decoder and an ensemble head ([`crate::ensemble`]) are trained on.
    pub fn decoder_losses(
        &self,
        start: &Tensor,
        zq: &Tensor,
        tokens: &Tensor,
        terminal: &Tensor,
        cfg: &VqLossConfig,
        train: bool,
    ) -> DecoderLosses {
        let s = self.shape;
        let (o, a, d) = (s.obs_dim as i64, s.act_dim as i64, s.token_dim() as i64);
        let out = self.decode(start, zq, train);
        let pred = out.narrow(-1, 0, d);
        let p_term = out.narrow(-1, d, 1).squeeze_dim(-1);

        let weights = Tensor::cat(
            &[
                Tensor::ones([1 + o], (Kind::Float, tokens.device())),
                Tensor::full(
                    [d - 1 - o],
                    cfg.action_weight,
                    (Kind::Float, tokens.device()),
                ),
            ],
            0,
        );
        let live: Tensor = (terminal.ones_like() - terminal).unsqueeze(-1);
        let tau = cfg.return_expectile;
        let error = tokens - &pred;
        let squares = if tau == 0.5 {
            error.square()
        } else {
            Tensor::cat(
                &[
                    expectile_square(&error.narrow(-1, 0, 1), tau),
                    error.narrow(-1, 1, d - 1).square(),
                ],
                -1,
            )
        };
        let reconstruction = (squares * &weights * &live).mean(Kind::Float);
        let terminal_loss = p_term
            .clamp(1e-6, 1.0 - 1e-6)
            .binary_cross_entropy::<Tensor>(terminal, None, tch::Reduction::Mean);
        let window_return = |t: &Tensor| t.select(-1, 0).mean_dim(1, false, Kind::Float);
        let returns = if tau == 0.5 {
            window_return(&pred).mse_loss(&window_return(tokens), tch::Reduction::Mean)
        } else {
            expectile_square(&(window_return(tokens) - window_return(&pred)), tau).mean(Kind::Float)
        };
        let next_state = pred
            .select(1, 1)
            .narrow(-1, 1, o)
            .mse_loss(&tokens.select(1, 1).narrow(-1, 1, o), tch::Reduction::Mean);
        let first_action = pred.select(1, 0).narrow(-1, 1 + o, a).mse_loss(
            &tokens.select(1, 0).narrow(-1, 1 + o, a),
            tch::Reduction::Mean,
        );
        let total = &reconstruction
            + &terminal_loss
            + &returns * cfg.return_weight
            + &next_state * cfg.state_weight
            + &first_action * cfg.first_action_weight;
        DecoderLosses {
            total,
            reconstruction,
            terminal: terminal_loss,
            returns,
            next_state,
            first_action,
        }
    }

    /// One training forward pass: all loss terms, and (when `train`) one EMA codebook update.
    /// tokens [B, T, token_dim] (normalized), terminal [B, T] (1 on padding tokens).
    pub fn losses(
        &mut self,
        tokens: &Tensor,
        terminal: &Tensor,
        cfg: &VqLossConfig,
        train: bool,
    ) -> VqLosses {
        let ze_full = self.encode(&Self::input(tokens, terminal), train);
        let ze_mask = self.encode(&Self::input(&Self::mask_returns(tokens), terminal), train);
        let codes = self.codebook.nearest(&ze_mask.detach());
        let zq = self.codebook.lookup(&codes);
        let zq_st = &ze_mask + (&zq - &ze_mask).detach();
        let restarted = if train {
            let c = self.config.code_dim as i64;
            self.codebook.ema_update(
                &ze_full.detach().reshape([-1, c]),
                &codes.reshape([-1]),
                cfg,
            )
        } else {
            0
        };
        let zq_bar = self.codebook.lookup(&codes).detach();

        let dec = self.decoder_losses(
            &self.start_states(tokens),
            &zq_st,
            tokens,
            terminal,
            cfg,
            train,
        );
        let alignment = match cfg.alignment {
            Alignment::L2 => ze_mask.mse_loss(&ze_full, tch::Reduction::Mean),
            Alignment::L1 => ze_mask.l1_loss(&ze_full, tch::Reduction::Mean),
        };
        let commitment = ze_mask.mse_loss(&zq_bar, tch::Reduction::Mean);
        let total = &dec.total + &alignment + &commitment * cfg.commitment;
        VqLosses {
            total,
            decoder: dec,
            alignment,
            commitment,
            codes,
            restarted_codes: restarted,
        }
    }
}
