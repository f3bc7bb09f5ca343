//! Training of the VQ-VAE and the prior: seeded, resumable from their own checkpoint directory,
//! with a progress bar showing the loss terms, codebook usage and tokens/s.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{nn, Device, Kind, Tensor};

use crate::checkpoint::{
    load_tensors, new_prior, new_vqvae, read_manifest, save_tensors, write_manifest, Manifest,
    TrainingRecord, PRIOR_FILE, TRAIN_STATE_DIR, VQVAE_FILE,
};
use crate::dataset::TokenDataset;
use crate::ModelError;

/// Optimizer and loop settings (ALGORITHM §2 defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    /// Total optimizer steps; a resumed run continues up to this many.
    pub steps: u64,
    pub batch_size: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub grad_clip: f64,
    pub seed: u64,
    /// Steps between checkpoint writes (the last step is always written).
    pub checkpoint_every: u64,
    pub progress: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 10_000,
            batch_size: 512,
            learning_rate: 1e-4,
            weight_decay: 0.1,
            beta1: 0.9,
            beta2: 0.95,
            grad_clip: 1.0,
            seed: 0,
            checkpoint_every: 1_000,
            progress: true,
        }
    }
}

/// AdamW with decoupled weight decay on matrix weights only (biases, LayerNorm, embeddings and
/// positions get none), global gradient-norm clipping, and state that can be saved to resume.
pub struct AdamW {
    names: Vec<String>,
    params: Vec<Tensor>,
    decay: Vec<bool>,
    /// First and second moments, one per parameter, same shapes.
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: u64,
}

impl AdamW {
    pub fn new(vs: &nn::VarStore) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let decay = vars
            .iter()
            .map(|(n, t)| n.ends_with(".weight") && t.dim() == 2)
            .collect();
        let m = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let v = vars.iter().map(|(_, t)| t.zeros_like()).collect();
        let (names, params) = vars.into_iter().unzip();
        Self {
            names,
            params,
            decay,
            m,
            v,
            step: 0,
        }
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// Clips the global gradient norm and takes one step; returns the norm before clipping.
    pub fn clip_and_step(&mut self, cfg: &TrainConfig) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.params.iter().map(|p| p.grad()).collect();
            let norm = grads
                .iter()
                .filter(|g| g.defined())
                .map(|g| g.square().sum(Kind::Float))
                .fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| {
                    a + b.to_device(Device::Cpu)
                })
                .sqrt()
                .double_value(&[]);
            let scale = if norm > cfg.grad_clip {
                cfg.grad_clip / (norm + 1e-6)
            } else {
                1.0
            };
            self.step += 1;
            let t = self.step as f64;
            let (b1, b2) = (cfg.beta1, cfg.beta2);
            let (c1, c2) = (1.0 - b1.powf(t), 1.0 - b2.powf(t));
            for (i, grad) in grads.iter().enumerate() {
                if !grad.defined() {
                    continue;
                }
                let g = grad * scale;
                let m = &self.m[i] * b1 + &g * (1.0 - b1);
                let v = &self.v[i] * b2 + g.square() * (1.0 - b2);
                self.m[i].copy_(&m);
                self.v[i].copy_(&v);
                let update = (&self.m[i] / c1) / ((&self.v[i] / c2).sqrt() + 1e-8);
                let p = &mut self.params[i];
                if self.decay[i] {
                    let _ = p.g_mul_scalar_(1.0 - cfg.learning_rate * cfg.weight_decay);
                }
                let _ = p.g_sub_(&(update * cfg.learning_rate));
            }
            norm
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let mut named: Vec<(String, Tensor)> = Vec::new();
        for (i, n) in self.names.iter().enumerate() {
            named.push((format!("m.{n}"), self.m[i].to_device(Device::Cpu)));
            named.push((format!("v.{n}"), self.v[i].to_device(Device::Cpu)));
        }
        named.push(("step".into(), Tensor::from_slice(&[self.step as i64])));
        Tensor::write_safetensors(&named, path)
            .map_err(|e| ModelError::Io(format!("{}: {e}", path.display())))
    }

    pub fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        let loaded: BTreeMap<String, Tensor> = Tensor::read_safetensors(path)
            .map_err(|e| {
                ModelError::Checkpoint(format!(
                    "{}: unreadable optimizer state: {e}",
                    path.display()
                ))
            })?
            .into_iter()
            .collect();
        for (i, n) in self.names.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{n}");
                let t = loaded.get(&key).ok_or_else(|| {
                    ModelError::Checkpoint(format!(
                        "{}: optimizer state lacks {key}",
                        path.display()
                    ))
                })?;
                tch::no_grad(|| slot.copy_(t));
            }
        }
        let step = loaded
            .get("step")
            .ok_or_else(|| ModelError::Checkpoint("optimizer state lacks step".into()))?;
        self.step = step.int64_value(&[0]) as u64;
        Ok(())
    }
}

/// The windows of one step's batch: a pure function of (seed, step), so a resumed run draws
/// exactly the batches the uninterrupted run would have drawn.
fn batch_indices(seed: u64, step: u64, batch: usize, n: usize) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step);
    (0..batch).map(|_| rng.random_range(0..n)).collect()
}

/// A progress bar on a terminal; elsewhere (a log file) [`log_line`] prints plain lines instead.
fn progress_bar(cfg: &TrainConfig, start: u64, what: &str) -> ProgressBar {
    if !cfg.progress || !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(cfg.steps);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {{elapsed_precise}}<{{eta_precise}} {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(start);
    bar
}

/// Where a run started, to fill its [`TrainingRecord`].
struct Progress {
    /// Step the run (or its resumption) started at.
    start: u64,
    began: Instant,
    tokens_per_step: f64,
}

impl Progress {
    fn record(
        &self,
        cfg: &TrainConfig,
        dataset: &str,
        digest: &str,
        done: u64,
        last: &BTreeMap<String, f64>,
    ) -> TrainingRecord {
        let wall = self.began.elapsed().as_secs_f64();
        TrainingRecord {
            dataset: dataset.into(),
            dataset_digest: digest.into(),
            steps: done,
            seed: cfg.seed,
            batch_size: cfg.batch_size,
            learning_rate: cfg.learning_rate,
            final_losses: last.clone(),
            tokens_per_second: (done - self.start) as f64 * self.tokens_per_step / wall,
            wall_seconds: wall,
        }
    }
}

/// Without a terminal, one plain progress line every `every` steps (for logs of background runs).
fn log_line(cfg: &TrainConfig, bar: &ProgressBar, what: &str, step: u64, every: u64) {
    if cfg.progress && bar.is_hidden() && (step.is_multiple_of(every) || step == cfg.steps) {
        eprintln!("{what} step {step}/{} {}", cfg.steps, bar.message());
    }
}

/// Codebook usage of a batch of codes: (perplexity, number of distinct codes).
pub fn code_usage(codes: &Tensor, k: i64) -> (f64, i64) {
    let counts = codes
        .reshape([-1])
        .bincount::<Tensor>(None, k)
        .to_kind(Kind::Float);
    let p = &counts / counts.sum(Kind::Float);
    let entropy = -(&p * (&p + 1e-12).log()).sum(Kind::Float).double_value(&[]);
    (
        entropy.exp(),
        counts.gt(0.0).sum(Kind::Int64).int64_value(&[]),
    )
}

fn batch_tensors(data: &TokenDataset, idx: &[usize], device: Device) -> (Tensor, Tensor) {
    let s = data.shape;
    let (tokens, terminal) = data.batch(idx);
    let b = idx.len() as i64;
    (
        Tensor::from_slice(&tokens)
            .view([b, s.tokens_per_window as i64, s.token_dim() as i64])
            .to_device(device),
        Tensor::from_slice(&terminal)
            .view([b, s.tokens_per_window as i64])
            .to_device(device),
    )
}

/// Mean VQ-VAE losses (eval mode, no codebook update) over a fixed set of windows.
pub fn eval_vqvae(
    model: &mut crate::vqvae::VqVae,
    data: &TokenDataset,
    windows: &[usize],
    loss: &crate::vqvae::VqLossConfig,
) -> BTreeMap<String, f64> {
    let device = model.codebook.embedding.device();
    let mut sums: BTreeMap<String, f64> = BTreeMap::new();
    let chunks: Vec<&[usize]> = windows.chunks(1024).collect();
    for chunk in &chunks {
        let (tokens, terminal) = batch_tensors(data, chunk, device);
        let l = tch::no_grad(|| model.losses(&tokens, &terminal, loss, false));
        let w = chunk.len() as f64 / windows.len() as f64;
        for (k, v) in [
            ("total", &l.total),
            ("reconstruction", &l.reconstruction),
            ("alignment", &l.alignment),
            ("commitment", &l.commitment),
        ] {
            *sums.entry(k.into()).or_default() += v.double_value(&[]) * w;
        }
    }
    sums
}

/// Trains (or resumes training of) the VQ-VAE into `dir`, writing the manifest and weights at
/// every checkpoint. `manifest` describes the model; its `vqvae` record is filled in.
pub fn train_vqvae(
    data: &TokenDataset,
    dataset_name: &str,
    dataset_digest: &str,
    mut manifest: Manifest,
    cfg: &TrainConfig,
    dir: &Path,
) -> Result<Manifest, ModelError> {
    let device = Device::Cpu;
    let state_path = dir.join(TRAIN_STATE_DIR).join("vqvae.optim.safetensors");
    let (mut vs, mut model) = new_vqvae(&manifest, device);
    let mut opt = AdamW::new(&vs);
    if let (Ok(existing), true) = (read_manifest(dir), state_path.exists()) {
        if existing.vqvae.is_some() {
            if existing.shape != manifest.shape || existing.model != manifest.model {
                return Err(ModelError::Checkpoint(format!(
                    "{}: holds a different model; choose another --out to start fresh",
                    dir.display()
                )));
            }
            load_tensors(&mut vs, &dir.join(VQVAE_FILE))?;
            opt.load(&state_path)?;
            manifest = existing;
        }
    }
    std::fs::create_dir_all(dir.join(TRAIN_STATE_DIR))
        .map_err(|e| ModelError::Io(e.to_string()))?;
    let start = opt.step;
    let bar = progress_bar(cfg, start, "vqvae");
    let began = Instant::now();
    let tokens_per_step = (cfg.batch_size * data.shape.tokens_per_window) as f64;
    let k = manifest.model.codebook_size as i64;
    let mut last: BTreeMap<String, f64> = BTreeMap::new();
    let mut restarted_total = 0;
    for step in start..cfg.steps {
        tch::manual_seed((cfg.seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)) as i64);
        let idx = batch_indices(cfg.seed, step, cfg.batch_size, data.len());
        let (tokens, terminal) = batch_tensors(data, &idx, device);
        let l = model.losses(&tokens, &terminal, &manifest.loss, true);
        opt.zero_grad();
        l.total.backward();
        let grad_norm = opt.clip_and_step(cfg);
        restarted_total += l.restarted_codes;
        let done = step + 1;
        if done % 50 == 0 || done == cfg.steps {
            let (perplexity, used) = code_usage(&l.codes, k);
            let dead = model
                .codebook
                .ema_count
                .lt(manifest.loss.dead_code_threshold * 10.0)
                .sum(Kind::Int64)
                .int64_value(&[]);
            let rate = (done - start) as f64 * tokens_per_step / began.elapsed().as_secs_f64();
            last = [
                ("total", l.total.double_value(&[])),
                ("reconstruction", l.reconstruction.double_value(&[])),
                ("terminal", l.terminal.double_value(&[])),
                ("returns", l.returns.double_value(&[])),
                ("next_state", l.next_state.double_value(&[])),
                ("first_action", l.first_action.double_value(&[])),
                ("alignment", l.alignment.double_value(&[])),
                ("commitment", l.commitment.double_value(&[])),
                ("perplexity", perplexity),
                ("codes_used_in_batch", used as f64),
                ("near_dead_codes", dead as f64),
                ("restarted_codes", restarted_total as f64),
                ("grad_norm", grad_norm),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
            bar.set_message(format!(
                "loss {:.4} rec {:.4} align {:.4} commit {:.4} | ppl {:.1} used {used} dead {dead} | {:.0} tok/s",
                last["total"], last["reconstruction"], last["alignment"], last["commitment"], perplexity, rate
            ));
        }
        bar.set_position(done);
        log_line(cfg, &bar, "vqvae", done, 250);
        if done % cfg.checkpoint_every == 0 || done == cfg.steps {
            let progress = Progress {
                start,
                began,
                tokens_per_step,
            };
            manifest.vqvae = Some(progress.record(cfg, dataset_name, dataset_digest, done, &last));
            save_tensors(&vs, &dir.join(VQVAE_FILE))?;
            opt.save(&state_path)?;
            write_manifest(dir, &manifest)?;
        }
    }
    bar.finish();
    Ok(manifest)
}

/// The codes [N, T] the frozen VQ-VAE assigns to every window, and their start states [N, O].
pub fn encode_windows(model: &crate::vqvae::VqVae, data: &TokenDataset) -> (Tensor, Tensor) {
    let s = data.shape;
    let all: Vec<usize> = (0..data.len()).collect();
    let mut codes = Vec::new();
    let mut states = Vec::new();
    for chunk in all.chunks(4096) {
        let (tokens, terminal) = batch_tensors(data, chunk, Device::Cpu);
        codes.push(model.codes(&tokens, &terminal));
        states.push(tokens.select(1, 0).narrow(-1, 1, s.obs_dim as i64));
    }
    (Tensor::cat(&codes, 0), Tensor::cat(&states, 0))
}

/// Cross-entropy (nats) of the empirical code marginal: what a prior that ignores the state and
/// the previous code would score. The trained prior must beat it.
pub fn marginal_cross_entropy(codes: &Tensor, k: i64) -> f64 {
    let counts = codes
        .reshape([-1])
        .bincount::<Tensor>(None, k)
        .to_kind(Kind::Float);
    let p = &counts / counts.sum(Kind::Float);
    -(&p * (&p + 1e-12).log()).sum(Kind::Float).double_value(&[])
}

/// Trains (or resumes) the prior of the checkpoint in `dir`, whose VQ-VAE must be trained.
pub fn train_prior(
    data: &TokenDataset,
    dataset_name: &str,
    dataset_digest: &str,
    cfg: &TrainConfig,
    dir: &Path,
) -> Result<Manifest, ModelError> {
    let device = Device::Cpu;
    let mut manifest = read_manifest(dir)?;
    if manifest.vqvae.is_none() {
        return Err(ModelError::Checkpoint(format!(
            "{}: train the VQ-VAE first (no vqvae record)",
            dir.display()
        )));
    }
    if manifest.shape != data.shape {
        return Err(ModelError::Dataset(format!(
            "shape: the dataset's tokens {:?} differ from the checkpoint's {:?}",
            data.shape, manifest.shape
        )));
    }
    let (mut vq_vs, vqvae) = new_vqvae(&manifest, device);
    load_tensors(&mut vq_vs, &dir.join(VQVAE_FILE))?;
    let (codes, states) = encode_windows(&vqvae, data);
    let k = manifest.model.codebook_size as i64;
    let marginal = marginal_cross_entropy(&codes, k);

    let state_path = dir.join(TRAIN_STATE_DIR).join("prior.optim.safetensors");
    let (mut vs, prior) = new_prior(&manifest, device);
    let mut opt = AdamW::new(&vs);
    if manifest.prior.is_some() && state_path.exists() {
        load_tensors(&mut vs, &dir.join(PRIOR_FILE))?;
        opt.load(&state_path)?;
    }
    std::fs::create_dir_all(dir.join(TRAIN_STATE_DIR))
        .map_err(|e| ModelError::Io(e.to_string()))?;
    let start = opt.step;
    let bar = progress_bar(cfg, start, "prior");
    let began = Instant::now();
    let n = codes.size()[0] as usize;
    let tokens_per_step = (cfg.batch_size * data.shape.tokens_per_window) as f64;
    let mut last: BTreeMap<String, f64> = BTreeMap::new();
    for step in start..cfg.steps {
        tch::manual_seed((cfg.seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)) as i64);
        let idx: Vec<i64> = batch_indices(cfg.seed, step, cfg.batch_size, n)
            .into_iter()
            .map(|i| i as i64)
            .collect();
        let idx = Tensor::from_slice(&idx);
        let loss = prior.loss(
            &codes.index_select(0, &idx),
            &states.index_select(0, &idx),
            true,
        );
        opt.zero_grad();
        loss.backward();
        opt.clip_and_step(cfg);
        let done = step + 1;
        if done % 50 == 0 || done == cfg.steps {
            let ce = loss.double_value(&[]);
            let rate = (done - start) as f64 * tokens_per_step / began.elapsed().as_secs_f64();
            last = [
                ("cross_entropy".to_string(), ce),
                ("marginal_cross_entropy".to_string(), marginal),
            ]
            .into_iter()
            .collect();
            bar.set_message(format!(
                "ce {ce:.4} (code marginal {marginal:.4}) | {rate:.0} tok/s"
            ));
        }
        bar.set_position(done);
        log_line(cfg, &bar, "prior", done, 250);
        if done % cfg.checkpoint_every == 0 || done == cfg.steps {
            let progress = Progress {
                start,
                began,
                tokens_per_step,
            };
            manifest.prior = Some(progress.record(cfg, dataset_name, dataset_digest, done, &last));
            save_tensors(&vs, &dir.join(PRIOR_FILE))?;
            opt.save(&state_path)?;
            write_manifest(dir, &manifest)?;
        }
    }
    bar.finish();
    Ok(manifest)
}

/// Mean prior cross-entropy over every window (eval mode).
pub fn eval_prior(prior: &crate::prior::Prior, codes: &Tensor, states: &Tensor) -> f64 {
    tch::no_grad(|| {
        let n = codes.size()[0];
        let mut total = 0.0;
        let mut start = 0;
        while start < n {
            let len = (n - start).min(4096);
            let l = prior
                .loss(
                    &codes.narrow(0, start, len),
                    &states.narrow(0, start, len),
                    false,
                )
                .double_value(&[]);
            total += l * len as f64;
            start += len;
        }
        total / n as f64
    })
}
