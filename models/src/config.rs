//! Per-environment data configuration and model-size presets. Both are stored in every checkpoint
//! manifest, so a checkpoint says exactly how its tokens were made and how big its networks are.

use serde::{Deserialize, Serialize};

use crate::ModelError;

/// How a dataset of one environment family is cut into tokens (ALGORITHM §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    /// Environment id the data came from, e.g. `lmap/HopperModNoise-v0`.
    pub env_id: String,
    /// Primitive actions per macro action (L).
    pub macro_len: usize,
    /// Tokens per training window (T); a window spans T·L steps.
    pub tokens_per_window: usize,
    /// Discount of the returns-to-go.
    pub discount: f32,
    /// Reward written (replacing the original) at a true terminal; `None` keeps the reward.
    pub termination_penalty: Option<f32>,
    /// Longest trajectory; also the period of synthesized time-outs when a file has none.
    pub max_path_length: usize,
}

impl EnvConfig {
    /// The configuration of a known family, chosen from the environment id.
    pub fn for_env(env_id: &str) -> Result<Self, ModelError> {
        let lower = env_id.to_ascii_lowercase();
        let (t, penalty, max_len) = if ["hopper", "walker", "halfcheetah", "ant"]
            .iter()
            .any(|f| lower.contains(f))
        {
            (2, Some(-1000.0), 1000)
        } else if lower.contains("hiv") {
            (2, None, 50)
        } else if lower.contains("currency") {
            (2, None, 20)
        } else if lower.contains("pointmass") {
            (2, None, 1000)
        } else {
            return Err(ModelError::Config(format!(
                "env_id: no data configuration for {env_id:?} (known families: hopper, walker2d, halfcheetah, hiv, currency, pointmass)"
            )));
        };
        Ok(Self {
            env_id: env_id.to_string(),
            macro_len: 3,
            tokens_per_window: t,
            discount: 0.99,
            termination_penalty: penalty,
            max_path_length: max_len,
        })
    }

    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field: &str, why: &str| Err(ModelError::Config(format!("{field}: {why}")));
        if self.macro_len == 0 {
            return bad("macro_len", "must be at least 1");
        }
        if self.tokens_per_window < 2 {
            return bad(
                "tokens_per_window",
                "must be at least 2 (a code and its outcome)",
            );
        }
        if !(self.discount > 0.0 && self.discount <= 1.0) {
            return bad("discount", "must lie in (0, 1]");
        }
        if self.max_path_length == 0 {
            return bad("max_path_length", "must be at least 1");
        }
        if let Some(p) = self.termination_penalty {
            if !p.is_finite() {
                return bad("termination_penalty", "must be finite");
            }
        }
        Ok(())
    }
}

/// Sizes of the VQ-VAE and the prior (ALGORITHM §2–3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Model width E of every Transformer.
    pub width: usize,
    pub heads: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    pub prior_layers: usize,
    /// Codebook size K.
    pub codebook_size: usize,
    /// Dimension of a code vector.
    pub code_dim: usize,
    pub dropout: f64,
}

impl ModelConfig {
    /// The official size: width 512 (4 heads × 128), 4 layers each, K = 512, code dimension 512.
    pub fn paper() -> Self {
        Self {
            width: 512,
            heads: 4,
            encoder_layers: 4,
            decoder_layers: 4,
            prior_layers: 4,
            codebook_size: 512,
            code_dim: 512,
            dropout: 0.1,
        }
    }

    /// The shipped CPU size (see the model README for the measurements behind it).
    pub fn cpu() -> Self {
        Self {
            width: 128,
            heads: 4,
            encoder_layers: 2,
            decoder_layers: 2,
            prior_layers: 2,
            codebook_size: 128,
            code_dim: 64,
            dropout: 0.1,
        }
    }

    pub fn preset(name: &str) -> Result<Self, ModelError> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            other => Err(ModelError::Config(format!(
                "preset: unknown {other:?} (expected paper or cpu)"
            ))),
        }
    }

    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |field: &str, why: String| Err(ModelError::Config(format!("{field}: {why}")));
        for (field, v) in [
            ("width", self.width),
            ("heads", self.heads),
            ("encoder_layers", self.encoder_layers),
            ("decoder_layers", self.decoder_layers),
            ("prior_layers", self.prior_layers),
            ("codebook_size", self.codebook_size),
            ("code_dim", self.code_dim),
        ] {
            if v == 0 {
                return bad(field, "must be at least 1".into());
            }
        }
        if !self.width.is_multiple_of(self.heads) {
            return bad(
                "heads",
                format!("{} does not divide width {}", self.heads, self.width),
            );
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout", "must lie in [0, 1)".into());
        }
        Ok(())
    }
}

/// Shapes of one environment's tokens, derived from the dataset and the [`EnvConfig`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TokenShape {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub macro_len: usize,
    pub tokens_per_window: usize,
}

impl TokenShape {
    /// Width of a token: `[R, s (O), a_t … a_{t+L-1} (L·A)]`.
    pub fn token_dim(&self) -> usize {
        1 + self.obs_dim + self.macro_len * self.act_dim
    }
    /// Width of the encoder input: the token plus its terminal flag.
    pub fn input_dim(&self) -> usize {
        self.token_dim() + 1
    }
    /// Width of a decoded token: the token plus the terminal probability.
    pub fn output_dim(&self) -> usize {
        self.token_dim() + 1
    }
    pub fn macro_dim(&self) -> usize {
        self.macro_len * self.act_dim
    }
}
