//! Decoder ensembles: extra decoders ("heads") trained on the frozen encoder and codebook of a
//! checkpoint's VQ-VAE, each on its own bootstrap resample of the training windows and from its
//! own initialization. A code means the same to every head, so their predicted returns can be
//! compared code by code: where the heads agree, the data pinned the answer down; where they
//! disagree, each is extrapolating (the planner's `support_measure = ensemble`, as MOPO and
//! 1R2R use the disagreement of a dynamics ensemble).
//!
//! The VQ-VAE's own decoder is head 0. Heads 1..=n are stored in [`ENSEMBLE_FILE`] as the
//! decoder's tensors under `head{k}.` (`head1.decoder.mix.weight`, ...), recorded in the
//! manifest's `ensemble` section and digest list. Training is resumable head by head: each
//! finished head is committed (file, then manifest) before the next starts.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};

use crate::checkpoint::{
    copy_named, new_vqvae, read_named_tensors, verify_file, write_manifest, write_named_tensors,
    Checkpoint, Manifest, TrainingRecord,
};
use crate::dataset::TokenDataset;
use crate::train::{
    batch_tensors, batch_windows, mean_over_windows, process_cpu_seconds, AdamW, TrainConfig,
};
use crate::vqvae::{VqLossConfig, VqVae};
use crate::ModelError;

pub const ENSEMBLE_FILE: &str = "ensemble.safetensors";
/// Variables of a VQ-VAE that belong to its decoder (what a head replaces).
const DECODER_PREFIX: &str = "decoder.";

/// The manifest's record of a decoder ensemble.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnsembleRecord {
    /// Heads besides the VQ-VAE's own decoder (heads 1..=extra_heads are in [`ENSEMBLE_FILE`]).
    pub extra_heads: usize,
    /// How each head was trained: `steps` per head, head k seeded `seed + k`; wall and CPU
    /// seconds summed over all heads.
    pub training: TrainingRecord,
    /// Each extra head's mean decoder losses on the VQ-VAE's validation windows (empty maps
    /// when it had none), and beside them head 0's, for comparison.
    pub validation: Vec<BTreeMap<String, f64>>,
    pub validation_head0: BTreeMap<String, f64>,
}

/// One extra head: a VQ-VAE whose encoder and codebook are the checkpoint's and whose decoder is
/// its own (a whole network, so that the engine packs it as it packs the VQ-VAE).
pub struct Head {
    pub vs: nn::VarStore,
    pub vqvae: VqVae,
}

fn is_decoder(name: &str) -> bool {
    name.starts_with(DECODER_PREFIX)
}

/// A head from the checkpoint's VQ-VAE tensors with its decoder's tensors taken from `decoder`
/// (keyed `{prefix}decoder.…`); every tensor is checked by [`copy_named`].
fn assemble(
    manifest: &Manifest,
    vqvae_tensors: &BTreeMap<String, Tensor>,
    decoder: &BTreeMap<String, Tensor>,
    prefix: &str,
    device: Device,
) -> Result<Head, ModelError> {
    let mut merged = BTreeMap::new();
    for (name, t) in vqvae_tensors {
        let t = if is_decoder(name) {
            let key = format!("{prefix}{name}");
            decoder.get(&key).ok_or_else(|| {
                ModelError::Checkpoint(format!("{ENSEMBLE_FILE}: tensor {key} is missing"))
            })?
        } else {
            t
        };
        merged.insert(name.clone(), t.shallow_clone());
    }
    let (mut vs, vqvae) = new_vqvae(manifest, device);
    copy_named(&mut vs, &merged, "", ENSEMBLE_FILE, true)?;
    Ok(Head { vs, vqvae })
}

/// The extra heads the manifest records (none without an `ensemble` section), checked against
/// their digest and the VQ-VAE's shapes; a tensor of the file that is no head's is refused.
pub fn load_heads(
    dir: &Path,
    manifest: &Manifest,
    vqvae_tensors: &BTreeMap<String, Tensor>,
    device: Device,
) -> Result<Vec<Head>, ModelError> {
    let Some(record) = &manifest.ensemble else {
        return Ok(Vec::new());
    };
    verify_file(dir, manifest, ENSEMBLE_FILE)?;
    let loaded = read_named_tensors(&dir.join(ENSEMBLE_FILE), "ensemble file")?;
    let n = record.extra_heads;
    if let Some(extra) = loaded.keys().find(|key| {
        let Some((head, name)) = key.split_once('.') else {
            return true;
        };
        let k = head
            .strip_prefix("head")
            .and_then(|k| k.parse::<usize>().ok());
        !(k.is_some_and(|k| (1..=n).contains(&k))
            && is_decoder(name)
            && vqvae_tensors.contains_key(name))
    }) {
        return Err(ModelError::Checkpoint(format!(
            "{ENSEMBLE_FILE}: unexpected tensor {extra} (the manifest records heads 1..={n} of \
             the VQ-VAE's decoder)"
        )));
    }
    (1..=n)
        .map(|k| {
            assemble(
                manifest,
                vqvae_tensors,
                &loaded,
                &format!("head{k}."),
                device,
            )
        })
        .collect()
}

/// Writes every head's decoder tensors to `path` (atomically).
pub fn save_heads(heads: &[Head], path: &Path) -> Result<(), ModelError> {
    let mut named = Vec::new();
    for (i, h) in heads.iter().enumerate() {
        let mut vars: Vec<(String, Tensor)> =
            h.vs.variables()
                .into_iter()
                .filter(|(n, _)| is_decoder(n))
                .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        named.extend(
            vars.into_iter()
                .map(|(n, t)| (format!("head{}.{n}", i + 1), t)),
        );
    }
    write_named_tensors(&named, path)
}

/// The decoder terms a head's training log and validation report.
const LOGGED: [&str; 4] = ["total", "reconstruction", "returns", "next_state"];

/// Mean decoder losses of `model` (eval mode, the checkpoint's loss weights `cfg`) over `windows`,
/// with the codes `encoder` assigns.
fn eval_decoder(
    model: &VqVae,
    encoder: &VqVae,
    data: &TokenDataset,
    windows: &[usize],
    cfg: &VqLossConfig,
) -> BTreeMap<String, f64> {
    mean_over_windows(data, windows, Device::Cpu, |tokens, terminal| {
        let zq = encoder.codebook.lookup(&encoder.codes(tokens, terminal));
        let start = encoder.start_states(tokens);
        model
            .decoder_losses(&start, &zq, tokens, terminal, cfg, false)
            .values(&LOGGED)
    })
}

/// Trains heads until the checkpoint in `dir` has `heads` in all (the VQ-VAE's decoder and
/// `heads − 1` extra ones), `cfg.steps` steps each, resuming after the last committed head.
/// Each head is trained on a bootstrap resample of the VQ-VAE's training windows (its
/// validation trajectories stay held out), from a fresh initialization seeded `cfg.seed + k`.
pub fn train_ensemble(
    data: &TokenDataset,
    dataset_name: &str,
    dataset_digest: &str,
    cfg: &TrainConfig,
    heads: usize,
    dir: &Path,
) -> Result<Manifest, ModelError> {
    if heads < 2 {
        return Err(ModelError::Config(format!(
            "heads: {heads}, expected at least 2 (the VQ-VAE's own decoder and one more)"
        )));
    }
    if cfg.batch_size == 0 || cfg.steps == 0 {
        return Err(ModelError::Config(
            "steps and batch_size must be at least 1".into(),
        ));
    }
    let mut ckpt = Checkpoint::load(dir, Device::Cpu)?;
    let mut manifest = ckpt.manifest.clone();
    if data.shape != manifest.shape {
        return Err(ModelError::Dataset(format!(
            "{dataset_name}: its windows are {:?}, the checkpoint's model needs {:?}",
            data.shape, manifest.shape
        )));
    }
    let mut record = match &manifest.ensemble {
        Some(e) => {
            let t = &e.training;
            if (t.steps, t.seed, t.batch_size) != (cfg.steps, cfg.seed, cfg.batch_size)
                || t.learning_rate != cfg.learning_rate
            {
                return Err(ModelError::Config(format!(
                    "the checkpoint's {} heads were trained with steps {}, seed {}, batch size {}, \
                     lr {}; continue with the same settings (or remove its ensemble section)",
                    e.extra_heads, t.steps, t.seed, t.batch_size, t.learning_rate
                )));
            }
            e.clone()
        }
        None => EnsembleRecord {
            extra_heads: 0,
            training: TrainingRecord::begun(dataset_name, dataset_digest, cfg, cfg.steps),
            validation: Vec::new(),
            validation_head0: BTreeMap::new(),
        },
    };
    let (fraction, split_seed) = manifest
        .vqvae_validation
        .as_ref()
        .map_or((0.0, cfg.seed), |v| (v.split.fraction, v.split.seed));
    let split = data.split(fraction, split_seed)?;
    let loss_cfg = manifest.loss.clone();
    record.validation_head0 =
        eval_decoder(&ckpt.vqvae, &ckpt.vqvae, data, &split.validation, &loss_cfg);
    let main_tensors: BTreeMap<String, Tensor> = ckpt.vqvae_vs.variables().into_iter().collect();
    for k in ckpt.heads.len() + 1..heads {
        let began = Instant::now();
        let began_cpu = process_cpu_seconds();
        let head_seed = cfg.seed + k as u64;
        tch::manual_seed(head_seed as i64);
        let (vs, fresh) = new_vqvae(&manifest, Device::Cpu);
        let fresh_decoder: BTreeMap<String, Tensor> = vs
            .variables()
            .into_iter()
            .filter(|(n, _)| is_decoder(n))
            .collect();
        drop((vs, fresh));
        let head = assemble(&manifest, &main_tensors, &fresh_decoder, "", Device::Cpu)?;
        for (name, t) in head.vs.variables() {
            if !is_decoder(&name) {
                let _ = t.set_requires_grad(false);
            }
        }
        let mut opt = AdamW::new(&head.vs);
        let mut rng = ChaCha8Rng::seed_from_u64(head_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let n = split.train.len();
        let bootstrap: Vec<usize> = (0..n)
            .map(|_| split.train[rng.random_range(0..n)])
            .collect();
        let mut last = BTreeMap::new();
        for step in 0..cfg.steps {
            tch::manual_seed((head_seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)) as i64);
            let idx = batch_windows(head_seed, step, cfg.batch_size, &bootstrap);
            let (tokens, terminal) = batch_tensors(data, &idx, Device::Cpu);
            let zq = tch::no_grad(|| {
                ckpt.vqvae
                    .codebook
                    .lookup(&ckpt.vqvae.codes(&tokens, &terminal))
            });
            let start = ckpt.vqvae.start_states(&tokens);
            let l = head
                .vqvae
                .decoder_losses(&start, &zq, &tokens, &terminal, &loss_cfg, true);
            opt.zero_grad();
            l.total.backward();
            opt.clip_and_step(cfg);
            let done = step + 1;
            if done.is_multiple_of(250) || done == cfg.steps {
                last = l
                    .values(&LOGGED)
                    .into_iter()
                    .map(|(name, v)| (name.to_string(), v))
                    .collect();
                if cfg.progress {
                    eprintln!(
                        "ensemble head {k}/{} step {done}/{} loss {:.4} rec {:.4} returns {:.4}",
                        heads - 1,
                        cfg.steps,
                        last["total"],
                        last["reconstruction"],
                        last["returns"]
                    );
                }
            }
        }
        let wall = began.elapsed().as_secs_f64();
        record.validation.push(eval_decoder(
            &head.vqvae,
            &ckpt.vqvae,
            data,
            &split.validation,
            &loss_cfg,
        ));
        ckpt.heads.push(head);
        record.extra_heads = ckpt.heads.len();
        let t = &mut record.training;
        t.final_losses = last;
        t.tokens_per_second =
            (cfg.steps as usize * cfg.batch_size * data.shape.tokens_per_window) as f64 / wall;
        t.wall_seconds += wall;
        t.cpu_seconds += process_cpu_seconds() - began_cpu;
        // The file first, then the manifest naming it (with its digest).
        save_heads(&ckpt.heads, &dir.join(ENSEMBLE_FILE))?;
        manifest.ensemble = Some(record.clone());
        manifest.record_file(dir, ENSEMBLE_FILE)?;
        write_manifest(dir, &manifest)?;
    }
    Ok(manifest)
}
