#![allow(dead_code)]
use lmap_models::config::{EnvConfig, ModelConfig};

/// A model small enough to train in seconds in a test.
pub fn tiny_model() -> ModelConfig {
    ModelConfig {
        width: 32,
        heads: 2,
        encoder_layers: 1,
        decoder_layers: 1,
        prior_layers: 1,
        codebook_size: 16,
        code_dim: 8,
        dropout: 0.0,
    }
}

pub fn point_mass_env() -> EnvConfig {
    EnvConfig {
        env_id: "synthetic/PointMass-v0".into(),
        macro_len: 3,
        tokens_per_window: 2,
        discount: 0.99,
        termination_penalty: None,
        max_path_length: 60,
    }
}
