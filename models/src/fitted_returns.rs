//! Fitted returns: the decoder's returns refitted to an in-sample value, as IQL fits its critic,
//! on macros instead of single actions.
//!
//! The VQ-VAE's decoder learns R̂(s, z) from Monte Carlo returns: what the *behaviour* earned
//! after the macro. On data of a poor behaviour (currency's random data) that continuation is
//! poor, so a search whose leaves are valued by it prefers to cash in early, as the data did.
//! Here the return target of each token is bootstrapped instead,
//!
//!   y = r + γ^L·V(s′),  r the macro's own discounted rewards, s′ the state after it,
//!
//! and V(s) is fitted to the τ-expectile of the decoder's own R̂(s, z) over the codes the data
//! took at s (a separate small network, used only here). τ = 0.5 is a fitted evaluation of the
//! behaviour; τ > 0.5 an in-sample maximum: the value of continuing with the data's better macros,
//! never with one it lacks. The expectile is taken over R̂, a mean over next states, not over
//! sampled returns, so it does not flatter luck (an expectile of the Monte Carlo returns does:
//! `--return-expectile`, `docs/support.md`).
//!
//! Only the decoder changes; the encoder and codebook stay frozen, so every code means what it
//! meant and the prior (trained on the codes) stays valid. The result is a new checkpoint: the
//! source's manifest and prior, the refitted VQ-VAE, and a `fitted_returns` record.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::checkpoint::{
    save_tensors, write_manifest, Checkpoint, Manifest, TrainingRecord, MANIFEST_FILE, PRIOR_FILE,
    VQVAE_FILE,
};
use crate::dataset::TokenDataset;
use crate::train::{
    batch_tensors, batch_windows, mean_over_windows, process_cpu_seconds, AdamW, TrainConfig,
};
use crate::vqvae::{expectile_square, VqLossConfig, VqVae};
use crate::ModelError;

/// How the returns are refitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitConfig {
    /// τ of the value's expectile over the data's codes, in [0.5, 1).
    pub expectile: f64,
    /// Steps at the start that fit only the value network (to the decoder's returns as they
    /// are), so that the first bootstrapped targets are not a random network's.
    pub warmup_steps: u64,
    /// Polyak rate of the target value network the targets are computed with.
    pub target_rate: f64,
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            expectile: 0.7,
            warmup_steps: 500,
            target_rate: 0.005,
        }
    }
}

/// The manifest's record of a refit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FittedReturnsRecord {
    pub fit: FitConfig,
    /// The checkpoint the refit started from: its directory as given and its digest.
    pub source: String,
    pub source_digest: String,
    pub training: TrainingRecord,
    /// Decoder losses on the VQ-VAE's validation windows (its training windows if it held none
    /// out) against the data's own (Monte Carlo)
    /// targets, before and after: what the refit cost the reconstruction, and how far it moved
    /// the returns (`returns`, by design no longer the Monte Carlo ones).
    pub validation_before: BTreeMap<String, f64>,
    pub validation_after: BTreeMap<String, f64>,
    /// Mean over the same windows of the bootstrapped target minus the Monte Carlo return
    /// of token 0, in the return's raw units: what the data's better continuations add.
    pub mean_target_lift: f64,
}

/// V(s): a small MLP over the normalized state, in normalized return units.
fn value_net(vs: &nn::Path, obs_dim: usize) -> nn::Sequential {
    let width = 256;
    nn::seq()
        .add(nn::linear(
            vs / "l0",
            obs_dim as i64,
            width,
            Default::default(),
        ))
        .add_fn(|x| x.relu())
        .add(nn::linear(vs / "l1", width, width, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(vs / "l2", width, 1, Default::default()))
}

const LOGGED: [&str; 5] = [
    "total",
    "reconstruction",
    "returns",
    "next_state",
    "first_action",
];

/// Return targets of the windows `idx` (their tokens [B, T, token_dim], normalized): the tokens
/// with their return column replaced by R_b + γ^L·live·(V(s_c) − R_c) (normalized units: the
/// mean cancels), i.e. the macro's own rewards plus the discounted value V ([B·T, O] → [B·T, 1])
/// of where it leads ([`TokenDataset::successors`]). Padding tokens stay 0, and a token whose
/// trajectory ends inside its macro keeps its Monte Carlo return (nothing follows).
pub fn bootstrapped_targets(
    data: &TokenDataset,
    idx: &[usize],
    tokens: &Tensor,
    value: &impl Module,
    discount_l: f64,
) -> Tensor {
    let s = data.shape;
    let (b, t, o) = (
        idx.len() as i64,
        s.tokens_per_window as i64,
        s.obs_dim as i64,
    );
    let (states, returns, live) = data.successors(idx);
    let states = Tensor::from_slice(&states).view([b * t, o]);
    let returns = Tensor::from_slice(&returns).view([b, t]);
    let live = Tensor::from_slice(&live).view([b, t]);
    tch::no_grad(|| {
        let v = value.forward(&states).view([b, t]);
        let y = tokens.select(-1, 0) + (v - returns) * live * discount_l;
        let out = tokens.copy();
        out.narrow(-1, 0, 1).copy_(&y.unsqueeze(-1));
        out
    })
}

fn check(fit: &FitConfig, cfg: &TrainConfig) -> Result<(), ModelError> {
    if !(fit.expectile.is_finite() && (0.5..1.0).contains(&fit.expectile)) {
        return Err(ModelError::Config(format!(
            "expectile: {}, expected a number in [0.5, 1)",
            fit.expectile
        )));
    }
    if !(fit.target_rate.is_finite() && fit.target_rate > 0.0 && fit.target_rate <= 1.0) {
        return Err(ModelError::Config(format!(
            "target_rate: {}, expected a number in (0, 1]",
            fit.target_rate
        )));
    }
    if cfg.batch_size == 0 || cfg.steps == 0 {
        return Err(ModelError::Config(
            "steps and batch_size must be at least 1".into(),
        ));
    }
    if fit.warmup_steps >= cfg.steps {
        return Err(ModelError::Config(format!(
            "warmup_steps: {}, must be fewer than steps ({})",
            fit.warmup_steps, cfg.steps
        )));
    }
    Ok(())
}

/// Refits the returns of the checkpoint `src` (trained on `data`) and writes the result to `out`,
/// a new checkpoint directory (refused if it already holds one). Not resumable: on the shipped
/// sizes it takes minutes; a killed run leaves no manifest in `out` and is started again.
pub fn fit_returns(
    data: &TokenDataset,
    dataset_name: &str,
    dataset_digest: &str,
    cfg: &TrainConfig,
    fit: &FitConfig,
    src: &Path,
    out: &Path,
) -> Result<Manifest, ModelError> {
    check(fit, cfg)?;
    if out.join(MANIFEST_FILE).exists() {
        return Err(ModelError::Config(format!(
            "--out {}: already holds a checkpoint; choose another directory",
            out.display()
        )));
    }
    let ckpt = Checkpoint::load(src, Device::Cpu)?;
    let source_digest = ckpt.digest()?;
    let mut manifest = ckpt.manifest.clone();
    if data.shape != manifest.shape {
        return Err(ModelError::Dataset(format!(
            "{dataset_name}: its windows are {:?}, the checkpoint's model needs {:?}",
            data.shape, manifest.shape
        )));
    }
    if manifest.ensemble.is_some() {
        return Err(ModelError::Checkpoint(
            "ensemble: the checkpoint has a decoder ensemble, whose heads' returns would no longer \
             be comparable with the refitted decoder's; refit a checkpoint without one"
                .into(),
        ));
    }
    if manifest.fitted_returns.is_some() {
        return Err(ModelError::Checkpoint(
            "fitted_returns: the checkpoint's returns are already refitted; start from its source"
                .into(),
        ));
    }
    let (fraction, split_seed) = manifest
        .vqvae_validation
        .as_ref()
        .map_or((0.0, cfg.seed), |v| (v.split.fraction, v.split.seed));
    let split = data.split(fraction, split_seed)?;
    // What the record's validation and lift are measured on: the held-out windows, or the
    // training windows when the source held none out.
    let measured = if split.validation.is_empty() {
        &split.train
    } else {
        &split.validation
    };
    // The bootstrapped targets are fitted by their mean (the expectile is the value's).
    let loss_cfg = VqLossConfig {
        return_expectile: 0.5,
        ..manifest.loss.clone()
    };
    let discount_l = (manifest.env.discount as f64).powi(manifest.shape.macro_len as i32);
    let model: &VqVae = &ckpt.vqvae;
    let eval_mc = |model: &VqVae| {
        mean_over_windows(data, measured, Device::Cpu, |tokens, terminal| {
            let zq = model.codebook.lookup(&model.codes(tokens, terminal));
            let start = model.start_states(tokens);
            model
                .decoder_losses(&start, &zq, tokens, terminal, &loss_cfg, false)
                .values(&LOGGED)
        })
    };
    let validation_before = eval_mc(model);

    for (name, t) in ckpt.vqvae_vs.variables() {
        if !name.starts_with("decoder.") {
            let _ = t.set_requires_grad(false);
        }
    }
    let began = Instant::now();
    let began_cpu = process_cpu_seconds();
    tch::manual_seed(cfg.seed as i64);
    let value_vs = nn::VarStore::new(Device::Cpu);
    let value = value_net(&value_vs.root(), manifest.shape.obs_dim);
    let mut target_vs = nn::VarStore::new(Device::Cpu);
    let target = value_net(&target_vs.root(), manifest.shape.obs_dim);
    target_vs.copy(&value_vs)?;
    let mut opt = AdamW::new(&ckpt.vqvae_vs);
    let mut value_opt = AdamW::new(&value_vs);
    let pairs: Vec<(Tensor, Tensor)> = {
        let v = value_vs.variables();
        let mut t: Vec<_> = target_vs.variables().into_iter().collect();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        t.into_iter()
            .map(|(n, tt)| (tt, v[&n].shallow_clone()))
            .collect()
    };
    let mut last = BTreeMap::new();
    for step in 0..cfg.steps {
        tch::manual_seed((cfg.seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)) as i64);
        let idx = batch_windows(cfg.seed, step, cfg.batch_size, &split.train);
        let (tokens, terminal) = batch_tensors(data, &idx, Device::Cpu);
        let zq = tch::no_grad(|| model.codebook.lookup(&model.codes(&tokens, &terminal)));
        let start = model.start_states(&tokens);
        let fitting = step >= fit.warmup_steps;
        if fitting {
            let targets = bootstrapped_targets(data, &idx, &tokens, &target, discount_l);
            let l = model.decoder_losses(&start, &zq, &targets, &terminal, &loss_cfg, true);
            opt.zero_grad();
            l.total.backward();
            opt.clip_and_step(cfg);
            if (step + 1).is_multiple_of(250) || step + 1 == cfg.steps {
                last = l
                    .values(&LOGGED)
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect();
            }
        }
        // V(s) toward the τ-expectile of R̂(s, z) over the data's codes z at s.
        let q = tch::no_grad(|| {
            model
                .decode(&start, &zq.narrow(1, 0, 1), false)
                .select(-1, 0)
        });
        let v = value.forward(&start);
        let value_loss = expectile_square(&(q - &v), fit.expectile).mean(Kind::Float);
        value_opt.zero_grad();
        value_loss.backward();
        value_opt.clip_and_step(cfg);
        tch::no_grad(|| {
            for (t, p) in &pairs {
                t.shallow_clone()
                    .copy_(&(t * (1.0 - fit.target_rate) + p * fit.target_rate));
            }
        });
        let done = step + 1;
        if done.is_multiple_of(250) || done == cfg.steps {
            last.insert("value".into(), value_loss.double_value(&[]));
            if cfg.progress {
                let phase = if fitting { "fit" } else { "value warm-up" };
                eprintln!(
                    "fit-returns {phase} step {done}/{} value {:.4} returns {:.4} rec {:.4}",
                    cfg.steps,
                    last["value"],
                    last.get("returns").copied().unwrap_or(f64::NAN),
                    last.get("reconstruction").copied().unwrap_or(f64::NAN),
                );
            }
        }
    }
    let wall = began.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds() - began_cpu;
    let validation_after = eval_mc(model);
    let lift = {
        let sums = tch::no_grad(|| {
            let mut sum = 0f64;
            for chunk in measured.chunks(1024) {
                let (tokens, _) = batch_tensors(data, chunk, Device::Cpu);
                let y = bootstrapped_targets(data, chunk, &tokens, &target, discount_l);
                sum += (y.select(-1, 0).select(1, 0) - tokens.select(-1, 0).select(1, 0))
                    .sum(Kind::Float)
                    .double_value(&[]);
            }
            sum
        });
        sums / measured.len().max(1) as f64 * manifest.normalization.return_std as f64
    };
    manifest.fitted_returns = Some(FittedReturnsRecord {
        fit: fit.clone(),
        source: src.display().to_string(),
        source_digest,
        training: TrainingRecord {
            final_losses: last,
            tokens_per_second: (cfg.steps as usize * cfg.batch_size * data.shape.tokens_per_window)
                as f64
                / wall,
            wall_seconds: wall,
            cpu_seconds: cpu,
            ..TrainingRecord::begun(dataset_name, dataset_digest, cfg, cfg.steps)
        },
        validation_before,
        validation_after,
        mean_target_lift: lift,
    });
    // The weights first, then the manifest naming them: a killed write leaves no checkpoint.
    std::fs::create_dir_all(out).map_err(|e| ModelError::Io(format!("{}: {e}", out.display())))?;
    std::fs::copy(src.join(PRIOR_FILE), out.join(PRIOR_FILE))
        .map_err(|e| ModelError::Io(format!("{}: {e}", out.join(PRIOR_FILE).display())))?;
    save_tensors(&ckpt.vqvae_vs, &out.join(VQVAE_FILE))?;
    manifest.record_file(out, VQVAE_FILE)?;
    manifest.record_file(out, PRIOR_FILE)?;
    write_manifest(out, &manifest)?;
    Ok(manifest)
}
