//! Shared pieces of the benchmarks: the shapes they run at and the matrix-product rate they
//! compare against.

use std::time::{Duration, Instant};

use tch::{Device, Kind, Tensor};

use crate::config::{EnvConfig, ModelConfig, TokenShape};
use crate::dataset::Normalizer;
use crate::vqvae::VqLossConfig;
use crate::Manifest;

/// A manifest with Hopper's shapes (O = 11, A = 3, L = 3, T = 2), as the official latency
/// reference used, unit normalization, and `model`'s sizes.
pub fn hopper_manifest(model: ModelConfig) -> Manifest {
    let shape = TokenShape {
        obs_dim: 11,
        act_dim: 3,
        macro_len: 3,
        tokens_per_window: 2,
    };
    let norm = Normalizer {
        obs_mean: vec![0.0; 11],
        obs_std: vec![1.0; 11],
        act_mean: vec![0.0; 3],
        act_std: vec![1.0; 3],
        return_mean: 0.0,
        return_std: 1.0,
    };
    let env = EnvConfig {
        env_id: "lmap/HopperModNoise-v0".into(),
        macro_len: 3,
        tokens_per_window: 2,
        discount: 0.99,
        termination_penalty: Some(-1000.0),
        max_path_length: 1000,
    };
    Manifest::new(env, shape, model, VqLossConfig::default(), norm)
}

/// GFLOP/s of a plain [rows, E] × [E, 4E] product (a block's largest matmul) in `kind`
/// (Float or BFloat16): the best call over `budget` of calls, after one warm-up.
pub fn matmul_gflops(rows: i64, e: i64, kind: Kind, budget: Duration) -> f64 {
    let a = Tensor::randn([rows, e], (kind, Device::Cpu));
    let b = Tensor::randn([e, 4 * e], (kind, Device::Cpu));
    let _ = a.matmul(&b);
    let mut best = f64::INFINITY;
    let start = Instant::now();
    while start.elapsed() < budget || best.is_infinite() {
        let t = Instant::now();
        let _ = a.matmul(&b);
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (rows * e * 4 * e) as f64 / best / 1e9
}
