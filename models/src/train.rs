//! Training of the VQ-VAE and the prior: seeded, resumable from their own checkpoint directory,
//! with a progress bar showing the loss terms, codebook usage and tokens/s.
//!
//! A checkpoint directory while training:
//!
//! ```text
//! manifest.json                  written last at every checkpoint; records the digest of each weight file
//! vqvae.safetensors              served weights: those of the best validation loss (the latest without
//! prior.safetensors              a validation split)
//! metrics.jsonl                  one JSON object per logged step ([`MetricsLine`]), appended across resumes
//! train-state/vqvae.safetensors  everything a resume needs, in one file: latest weights (`param.*`),
//! train-state/prior.safetensors  optimizer moments (`m.*`, `v.*`, `step`), best weights (`best.*`), and
//!                                the progress as JSON (`meta`)
//! ```
//!
//! A checkpoint writes, each atomically, the state file, then the served weights, then the
//! manifest. Killed anywhere, the directory resumes: the state file is always whole (the old one
//! or the new one), and a state newer than the manifest is committed again on resume.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::checkpoint::{
    copy_named, file_record, load_tensors, new_prior, new_vqvae, partial_files, read_manifest,
    read_named_tensors, save_tensors, verify_file, write_bytes_atomic, write_manifest,
    write_named_tensors, Evaluation, Manifest, SplitRecord, TrainingRecord, ValidationRecord,
    MANIFEST_FILE, METRICS_FILE, PRIOR_FILE, TRAIN_STATE_DIR, VQVAE_FILE,
};
use crate::config::{ModelConfig, TokenShape};
use crate::dataset::{Split, TokenDataset};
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
    /// Fraction of the trajectories held out for validation (0 holds out none). The prior uses
    /// the VQ-VAE's split when the VQ-VAE had one.
    #[serde(default = "default_val_fraction")]
    pub val_fraction: f64,
    /// Steps between validation evaluations (the last step is always evaluated).
    #[serde(default = "default_eval_every")]
    pub eval_every: u64,
}

fn default_val_fraction() -> f64 {
    0.05
}
fn default_eval_every() -> u64 {
    500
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
            val_fraction: default_val_fraction(),
            eval_every: default_eval_every(),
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
    /// Decoupled weight decay on 2-D weights; the moments move in place (one operation each,
    /// about half the operations of writing the formulas out: a step of small tensors is
    /// dominated by the operations' fixed cost).
    pub fn clip_and_step(&mut self, cfg: &TrainConfig) -> f64 {
        tch::no_grad(|| {
            let grads: Vec<Tensor> = self.params.iter().map(|p| p.grad()).collect();
            let squares: Vec<Tensor> = grads
                .iter()
                .filter(|g| g.defined())
                .map(|g| {
                    let flat = g.reshape([-1]);
                    flat.dot(&flat)
                })
                .collect();
            let norm = if squares.is_empty() {
                0.0
            } else {
                Tensor::stack(&squares, 0)
                    .sum(Kind::Float)
                    .sqrt()
                    .double_value(&[])
            };
            let scale = if norm > cfg.grad_clip {
                cfg.grad_clip / (norm + 1e-6)
            } else {
                1.0
            };
            self.step += 1;
            let t = self.step as f64;
            let (b1, b2, lr) = (cfg.beta1, cfg.beta2, cfg.learning_rate);
            let (c1, c2) = (1.0 - b1.powf(t), 1.0 - b2.powf(t));
            for (i, grad) in grads.iter().enumerate() {
                if !grad.defined() {
                    continue;
                }
                let g = if scale == 1.0 {
                    grad.shallow_clone()
                } else {
                    grad * scale
                };
                // m ← β₁m + (1 − β₁)g,  v ← β₂v + (1 − β₂)g²
                let _ = self.m[i].lerp_(&g, 1.0 - b1);
                let _ = self.v[i].lerp_(&g.square(), 1.0 - b2);
                // p ← p − lr · (m / c₁) / (√(v / c₂) + ε)
                let mut denominator = self.v[i].sqrt();
                let _ = denominator.g_div_scalar_(c2.sqrt()).g_add_scalar_(1e-8);
                let p = &mut self.params[i];
                if self.decay[i] {
                    let _ = p.g_mul_scalar_(1.0 - lr * cfg.weight_decay);
                }
                let _ = p.addcdiv_(&(&self.m[i] * (-lr / c1)), &denominator);
            }
            norm
        })
    }

    /// The optimizer state as named tensors: `m.NAME`, `v.NAME` and `step`.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut named: Vec<(String, Tensor)> = Vec::new();
        for (i, n) in self.names.iter().enumerate() {
            named.push((format!("m.{n}"), self.m[i].to_device(Device::Cpu)));
            named.push((format!("v.{n}"), self.v[i].to_device(Device::Cpu)));
        }
        named.push(("step".into(), Tensor::from_slice(&[self.step as i64])));
        named
    }

    /// Restores the state of [`AdamW::state_tensors`]; `file` names the source in errors.
    pub fn load_state(
        &mut self,
        loaded: &BTreeMap<String, Tensor>,
        file: &str,
    ) -> Result<(), ModelError> {
        for (i, n) in self.names.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{n}");
                let t = loaded.get(&key).ok_or_else(|| {
                    ModelError::Checkpoint(format!("{file}: optimizer state lacks {key}"))
                })?;
                if t.size() != slot.size() {
                    return Err(ModelError::Checkpoint(format!(
                        "{file}: optimizer state {key} has shape {:?}, the model needs {:?}",
                        t.size(),
                        slot.size()
                    )));
                }
                tch::no_grad(|| slot.copy_(t));
            }
        }
        let step = loaded
            .get("step")
            .ok_or_else(|| ModelError::Checkpoint(format!("{file}: optimizer state lacks step")))?;
        self.step = step.int64_value(&[0]) as u64;
        Ok(())
    }

    /// Writes the optimizer state atomically.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        write_named_tensors(&self.state_tensors(), path)
    }

    pub fn load(&mut self, path: &Path) -> Result<(), ModelError> {
        let loaded = read_named_tensors(path, "optimizer state")?;
        self.load_state(&loaded, &path.display().to_string())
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

/// CPU seconds this process has used so far, every thread (user + system).
pub(crate) fn process_cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec to write; CLOCK_PROCESS_CPUTIME_ID exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    if rc == 0 {
        t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
    } else {
        0.0
    }
}

/// Where a run started, to fill its [`TrainingRecord`].
struct Progress {
    /// Step the run (or its resumption) started at.
    start: u64,
    began: Instant,
    /// Wall-clock seconds of the invocations before this one, up to the step it resumed
    /// (the time a killed run spent past its last checkpoint is redone, so it is not counted).
    earlier_seconds: f64,
    /// The same in CPU seconds, and this process's CPU seconds when the run began.
    earlier_cpu_seconds: f64,
    began_cpu: f64,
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
            final_losses: last.clone(),
            tokens_per_second: (done - self.start) as f64 * self.tokens_per_step / wall,
            wall_seconds: self.earlier_seconds + wall,
            cpu_seconds: self.earlier_cpu_seconds + (process_cpu_seconds() - self.began_cpu),
            ..TrainingRecord::begun(dataset, digest, cfg, done)
        }
    }
}

impl TrainingRecord {
    /// The record of a run of `cfg` on a dataset, before any time or loss is measured.
    pub fn begun(dataset: &str, digest: &str, cfg: &TrainConfig, steps: u64) -> Self {
        TrainingRecord {
            dataset: dataset.into(),
            dataset_digest: digest.into(),
            steps,
            seed: cfg.seed,
            batch_size: cfg.batch_size,
            learning_rate: cfg.learning_rate,
            final_losses: BTreeMap::new(),
            tokens_per_second: 0.0,
            wall_seconds: 0.0,
            cpu_seconds: 0.0,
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

pub(crate) fn batch_tensors(
    data: &TokenDataset,
    idx: &[usize],
    device: Device,
) -> (Tensor, Tensor) {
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
    mean_over_windows(data, windows, device, |tokens, terminal| {
        let l = model.losses(tokens, terminal, loss, false);
        [
            ("total", &l.total),
            ("reconstruction", &l.decoder.reconstruction),
            ("alignment", &l.alignment),
            ("commitment", &l.commitment),
        ]
        .map(|(k, v)| (k, v.double_value(&[])))
        .to_vec()
    })
}

/// The mean over `windows` of the named losses that `losses` gives for a batch, computed 1,024
/// windows at a time without gradients (each batch weighted by its share of the windows).
pub(crate) fn mean_over_windows(
    data: &TokenDataset,
    windows: &[usize],
    device: Device,
    mut losses: impl FnMut(&Tensor, &Tensor) -> Vec<(&'static str, f64)>,
) -> BTreeMap<String, f64> {
    let mut sums: BTreeMap<String, f64> = BTreeMap::new();
    tch::no_grad(|| {
        for chunk in windows.chunks(1024) {
            let (tokens, terminal) = batch_tensors(data, chunk, device);
            let w = chunk.len() as f64 / windows.len() as f64;
            for (k, v) in losses(&tokens, &terminal) {
                *sums.entry(k.into()).or_default() += v * w;
            }
        }
    });
    sums
}

/// One line of `metrics.jsonl`: a logged training step (every 50 steps, every evaluation and
/// the last step).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsLine {
    /// `vqvae` or `prior`.
    pub phase: String,
    pub step: u64,
    /// Training tokens per second since this run (or its resumption) started.
    pub tokens_per_second: f64,
    /// The loss terms of this step's training batch (what the record's `final_losses` holds).
    #[serde(deserialize_with = "nan_for_null")]
    pub train: BTreeMap<String, f64>,
    /// The validation losses, on the steps they were computed.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "opt_nan_for_null"
    )]
    pub val: Option<BTreeMap<String, f64>>,
}

/// JSON has no NaN: serde_json writes `null`, read back here as NaN.
fn nan_for_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
    let m: BTreeMap<String, Option<f64>> = Deserialize::deserialize(d)?;
    Ok(m.into_iter()
        .map(|(k, v)| (k, v.unwrap_or(f64::NAN)))
        .collect())
}

fn opt_nan_for_null<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Option<BTreeMap<String, f64>>, D::Error> {
    let m: Option<BTreeMap<String, Option<f64>>> = Deserialize::deserialize(d)?;
    Ok(m.map(|m| {
        m.into_iter()
            .map(|(k, v)| (k, v.unwrap_or(f64::NAN)))
            .collect()
    }))
}

/// Parses metrics lines. A last line without its newline (an append cut by a kill) is left
/// out; returns the lines and the length of the text they came from.
fn parse_metrics(text: &str) -> Result<(Vec<MetricsLine>, usize), ModelError> {
    let complete = text.rfind('\n').map_or(0, |i| i + 1);
    let mut out = Vec::new();
    for (i, line) in text[..complete].lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        out.push(
            serde_json::from_str(line).map_err(|e| {
                ModelError::Checkpoint(format!("{METRICS_FILE}: line {}: {e}", i + 1))
            })?,
        );
    }
    Ok((out, complete))
}

fn read_text(path: &Path) -> Result<String, ModelError> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(t),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(String::new()),
        Err(e) => Err(ModelError::Io(format!("{}: {e}", path.display()))),
    }
}

/// The lines of `dir/metrics.jsonl` (none when there is no file). A cut last line is skipped;
/// any other line that does not parse is an error that names it.
pub fn read_metrics(dir: &Path) -> Result<Vec<MetricsLine>, ModelError> {
    Ok(parse_metrics(&read_text(&dir.join(METRICS_FILE))?)?.0)
}

/// The metrics file of a run, open to append.
struct MetricsLog {
    file: std::fs::File,
    path: PathBuf,
}

impl MetricsLog {
    /// Keeps the lines that `keep` accepts (a resumed phase drops its lines past the step it
    /// resumes from, which a killed run logged after its last checkpoint, so no step appears
    /// twice) and a cut last line; then opens the file to append.
    fn open(dir: &Path, keep: impl Fn(&MetricsLine) -> bool) -> Result<Self, ModelError> {
        let path = dir.join(METRICS_FILE);
        let text = read_text(&path)?;
        let (lines, complete) = parse_metrics(&text)?;
        let kept: Vec<&MetricsLine> = lines.iter().filter(|l| keep(l)).collect();
        if kept.len() != lines.len() || complete != text.len() {
            let mut out = String::new();
            for l in kept {
                out += &serde_json::to_string(l).map_err(|e| ModelError::Io(e.to_string()))?;
                out.push('\n');
            }
            write_bytes_atomic(&path, out.as_bytes())?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| ModelError::Io(format!("{}: {e}", path.display())))?;
        Ok(Self { file, path })
    }

    fn append(&mut self, line: &MetricsLine) -> Result<(), ModelError> {
        let mut text = serde_json::to_string(line).map_err(|e| ModelError::Io(e.to_string()))?;
        text.push('\n');
        // One write per line: a kill cuts at most the last line, which readers skip.
        self.file
            .write_all(text.as_bytes())
            .map_err(|e| ModelError::Io(format!("{}: {e}", self.path.display())))
    }

    fn sync(&self) -> Result<(), ModelError> {
        self.file
            .sync_data()
            .map_err(|e| ModelError::Io(format!("{}: {e}", self.path.display())))
    }
}

/// The progress of a phase, stored as JSON inside its state file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StateMeta {
    phase: String,
    /// Optimizer steps taken; the state's weights are those after this step.
    step: u64,
    shape: TokenShape,
    model: ModelConfig,
    /// The record the manifest gets at this step.
    record: TrainingRecord,
    validation: Option<ValidationRecord>,
    /// Codebook restarts so far (VQ-VAE).
    restarted_codes: i64,
    /// Digest of the VQ-VAE weights whose codes the prior trains on.
    vqvae_sha256: Option<String>,
}

/// `train-state/PHASE.safetensors`: the one file a resume reads.
pub fn state_path(dir: &Path, phase: &str) -> PathBuf {
    dir.join(TRAIN_STATE_DIR)
        .join(format!("{phase}.safetensors"))
}

/// The optimizer file of checkpoints written before the state file existed (resumable, once).
fn legacy_optim_path(dir: &Path, phase: &str) -> PathBuf {
    dir.join(TRAIN_STATE_DIR)
        .join(format!("{phase}.optim.safetensors"))
}

fn relative(dir: &Path, path: &Path) -> String {
    path.strip_prefix(dir).unwrap_or(path).display().to_string()
}

fn write_state(
    path: &Path,
    vs: &nn::VarStore,
    opt: &AdamW,
    best: Option<&[(String, Tensor)]>,
    meta: &StateMeta,
) -> Result<(), ModelError> {
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, v)| (format!("param.{k}"), v))
        .collect();
    named.extend(opt.state_tensors());
    if let Some(best) = best {
        named.extend(
            best.iter()
                .map(|(k, v)| (format!("best.{k}"), v.shallow_clone())),
        );
    }
    let json = serde_json::to_vec(meta).map_err(|e| ModelError::Io(e.to_string()))?;
    named.push(("meta".into(), Tensor::from_slice(&json)));
    write_named_tensors(&named, path)
}

fn read_meta(loaded: &mut BTreeMap<String, Tensor>, file: &str) -> Result<StateMeta, ModelError> {
    let meta = loaded
        .remove("meta")
        .ok_or_else(|| ModelError::Checkpoint(format!("{file}: lacks its meta record")))?;
    let bytes = Vec::<u8>::try_from(&meta)
        .map_err(|e| ModelError::Checkpoint(format!("{file}: unreadable meta record: {e}")))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| ModelError::Checkpoint(format!("{file}: unreadable meta record: {e}")))
}

/// The step a phase's state file would resume from (`None` without one). Reads the whole file.
pub fn state_step(dir: &Path, phase: &str) -> Result<Option<u64>, ModelError> {
    let path = state_path(dir, phase);
    if !path.exists() {
        return Ok(None);
    }
    let file = relative(dir, &path);
    let mut loaded = read_named_tensors(&path, "training state")?;
    Ok(Some(read_meta(&mut loaded, &file)?.step))
}

/// A deep copy of every variable (the weights of the best evaluation so far).
fn snapshot(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = tch::no_grad(|| {
        vs.variables()
            .into_iter()
            .map(|(k, v)| (k, v.detach().to_device(Device::Cpu).copy()))
            .collect()
    });
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// What a phase shares between the VQ-VAE and the prior: resuming, the validation record and
/// the weights it selects, metrics, and checkpoints.
struct Run<'a> {
    phase: &'static str,
    weights: &'static str,
    dir: &'a Path,
    manifest: Manifest,
    meta: StateMeta,
    /// Weights of the best evaluation; `None` until the first one (the latest weights are served).
    best: Option<Vec<(String, Tensor)>>,
    /// The served weight file does not hold `best` yet.
    best_dirty: bool,
    /// The step the manifest records for this phase.
    committed: Option<u64>,
    /// The split a resumed run holds out, (fraction, seed); `None` for a fresh run.
    resumed_split: Option<(f64, u64)>,
    metrics: MetricsLog,
    progress: Progress,
}

impl<'a> Run<'a> {
    /// Resumes `phase` in `dir` into `vs` and `opt` from its state file, or starts it fresh.
    ///
    /// Resumable: a state file at the manifest's step, or newer (a checkpoint killed before its
    /// manifest: committed again at once); leftover `.partial` files (removed). Errors, naming
    /// the file: a state file that is unreadable, older than the manifest, of another model or
    /// dataset; a manifest that records training whose state is missing.
    #[allow(clippy::too_many_arguments)]
    fn open(
        phase: &'static str,
        dir: &'a Path,
        cfg: &TrainConfig,
        dataset: &str,
        digest: &str,
        manifest: Manifest,
        vs: &mut nn::VarStore,
        opt: &mut AdamW,
        tokens_per_step: f64,
    ) -> Result<Self, ModelError> {
        let weights = if phase == "vqvae" {
            VQVAE_FILE
        } else {
            PRIOR_FILE
        };
        for p in partial_files(dir) {
            eprintln!(
                "note: removing {}: an interrupted write, never read",
                relative(dir, &p)
            );
            std::fs::remove_file(&p)
                .map_err(|e| ModelError::Io(format!("{}: {e}", p.display())))?;
        }
        let committed_record = if phase == "vqvae" {
            manifest.vqvae.clone()
        } else {
            manifest.prior.clone()
        };
        let state = state_path(dir, phase);
        let state_file = relative(dir, &state);
        let legacy = legacy_optim_path(dir, phase);
        let fresh_meta = StateMeta {
            phase: phase.into(),
            step: 0,
            shape: manifest.shape,
            model: manifest.model.clone(),
            record: TrainingRecord::begun(dataset, digest, cfg, 0),
            validation: None,
            restarted_codes: 0,
            vqvae_sha256: None,
        };
        let mut best = None;
        let mut resumed_split = None;
        let meta = if state.exists() {
            let mut loaded = read_named_tensors(&state, "training state")?;
            let meta = read_meta(&mut loaded, &state_file)?;
            if meta.phase != phase || meta.shape != manifest.shape || meta.model != manifest.model {
                return Err(ModelError::Checkpoint(format!(
                    "{state_file}: holds a different model; choose another --out to start fresh"
                )));
            }
            if let Some(r) = &committed_record {
                if r.steps > meta.step {
                    return Err(ModelError::Checkpoint(format!(
                        "{state_file}: at step {}, older than the {} {phase} steps {MANIFEST_FILE} \
                         records: the state to resume them is incomplete; train into a new --out",
                        meta.step, r.steps
                    )));
                }
            }
            copy_named(vs, &loaded, "param.", &state_file, true)?;
            opt.load_state(&loaded, &state_file)?;
            if opt.step != meta.step {
                return Err(ModelError::Checkpoint(format!(
                    "{state_file}: optimizer at step {}, weights at step {}",
                    opt.step, meta.step
                )));
            }
            if meta.validation.as_ref().is_some_and(|v| v.best.is_some()) {
                let mut best_vs = if phase == "vqvae" {
                    new_vqvae(&manifest, Device::Cpu).0
                } else {
                    new_prior(&manifest, Device::Cpu).0
                };
                copy_named(&mut best_vs, &loaded, "best.", &state_file, true)?;
                best = Some(snapshot(&best_vs));
            }
            resumed_split = Some(
                meta.validation
                    .as_ref()
                    .map_or((0.0, 0), |v| (v.split.fraction, v.split.seed)),
            );
            meta
        } else if let Some(r) = &committed_record {
            if cfg.steps <= r.steps {
                // Nothing to train: the committed checkpoint is complete as it is.
                StateMeta {
                    step: r.steps,
                    record: r.clone(),
                    ..fresh_meta
                }
            } else if legacy.exists() {
                // A checkpoint from before the state file: served weights + optimizer moments.
                verify_file(dir, &manifest, weights)?;
                load_tensors(vs, &dir.join(weights))?;
                opt.load(&legacy)?;
                if opt.step != r.steps {
                    return Err(ModelError::Checkpoint(format!(
                        "{}: optimizer state at step {}, but {MANIFEST_FILE} records {} {phase} \
                         steps (an interrupted checkpoint); train into a new --out",
                        relative(dir, &legacy),
                        opt.step,
                        r.steps
                    )));
                }
                resumed_split = Some((0.0, 0));
                StateMeta {
                    step: r.steps,
                    record: r.clone(),
                    ..fresh_meta
                }
            } else {
                return Err(ModelError::Checkpoint(format!(
                    "{state_file}: missing: {MANIFEST_FILE} records {} {phase} steps, but the \
                     state to resume them (optimizer moments, latest weights) is gone (a shipped \
                     checkpoint, or {TRAIN_STATE_DIR}/ was removed); train into a new --out",
                    r.steps
                )));
            }
        } else {
            fresh_meta
        };
        if meta.step > 0 && meta.record.dataset_digest != digest {
            return Err(ModelError::Dataset(format!(
                "data: {dataset} ({digest}) is not the file this {phase} was trained on ({}, {}); \
                 resume on the same file or train into a new --out",
                meta.record.dataset, meta.record.dataset_digest
            )));
        }
        let committed = committed_record.map(|r| r.steps);
        let resumed = meta.step;
        let (earlier_seconds, earlier_cpu_seconds) = if resumed > 0 {
            (meta.record.wall_seconds, meta.record.cpu_seconds)
        } else {
            (0.0, 0.0)
        };
        // Nothing is created in `dir` before the checks above passed.
        let state_dir = dir.join(TRAIN_STATE_DIR);
        std::fs::create_dir_all(&state_dir)
            .map_err(|e| ModelError::Io(format!("{}: {e}", state_dir.display())))?;
        let metrics = MetricsLog::open(dir, |l| {
            if resumed == 0 && phase == "vqvae" {
                false
            } else {
                l.phase != phase || l.step <= resumed
            }
        })?;
        Ok(Self {
            phase,
            weights,
            dir,
            manifest,
            best_dirty: best.is_some() && committed != Some(meta.step),
            meta,
            best,
            committed,
            resumed_split,
            metrics,
            progress: Progress {
                start: resumed,
                began: Instant::now(),
                earlier_seconds,
                earlier_cpu_seconds,
                began_cpu: process_cpu_seconds(),
                tokens_per_step,
            },
        })
    }

    fn start(&self) -> u64 {
        self.meta.step
    }

    /// Commits a state that is newer than the manifest (a checkpoint killed before its manifest
    /// was written), saying so.
    fn commit_if_ahead(&mut self, vs: &nn::VarStore, opt: &AdamW) -> Result<(), ModelError> {
        if self.meta.step == 0 || self.committed == Some(self.meta.step) {
            return Ok(());
        }
        eprintln!(
            "note: {} is at step {}, newer than {MANIFEST_FILE} (a checkpoint was interrupted): \
             committing it",
            relative(self.dir, &state_path(self.dir, self.phase)),
            self.start()
        );
        self.commit(vs, opt)
    }

    /// The split this run must hold out: a resumed run's own, else `inherited` (the prior
    /// takes the VQ-VAE's), else `fraction` of the trajectories shuffled by `seed`.
    fn resolve_split(
        &self,
        fraction: f64,
        seed: u64,
        inherited: Option<&SplitRecord>,
    ) -> Result<(f64, u64), ModelError> {
        let (held, seed, whose) = match (self.resumed_split, inherited) {
            (Some((f, s)), _) => (f, s, "this checkpoint's training state"),
            (None, Some(s)) => (s.fraction, s.seed, "the VQ-VAE this prior encodes with"),
            (None, None) => return Ok((fraction, seed)),
        };
        if held != fraction {
            return Err(ModelError::Config(format!(
                "val_fraction: {fraction}, but {whose} holds out {held} of the trajectories \
                 (seed {seed}); keep --val-fraction {held}, or train into a new --out"
            )));
        }
        Ok((held, seed))
    }

    /// Starts (or continues) the validation record of `split`.
    fn init_validation(
        &mut self,
        split: &Split,
        fraction: f64,
        seed: u64,
        metric: &str,
        eval_every: u64,
    ) {
        if split.validation.is_empty() {
            self.meta.validation = None;
            return;
        }
        let record = SplitRecord {
            fraction,
            seed,
            trajectories: split.validation_trajectories.len(),
            total_trajectories: split.total_trajectories,
            windows: split.validation.len(),
            total_windows: split.train.len() + split.validation.len(),
        };
        match &mut self.meta.validation {
            Some(v) => {
                v.split = record;
                v.eval_every = eval_every;
            }
            None => {
                self.meta.validation = Some(ValidationRecord {
                    split: record,
                    metric: metric.into(),
                    eval_every,
                    best: None,
                    last: None,
                })
            }
        }
    }

    /// Records an evaluation; the weights become the best when its metric is the lowest yet.
    fn observe(&mut self, step: u64, losses: &BTreeMap<String, f64>, vs: &nn::VarStore) {
        let Some(v) = &mut self.meta.validation else {
            return;
        };
        let loss = losses.get(&v.metric).copied().unwrap_or(f64::NAN);
        let better = loss.is_finite()
            && v.best
                .as_ref()
                .is_none_or(|b| b.losses.get(&v.metric).is_none_or(|&l| loss < l));
        let eval = Evaluation {
            step,
            losses: losses.clone(),
        };
        if better {
            v.best = Some(eval.clone());
            self.best = Some(snapshot(vs));
            self.best_dirty = true;
        }
        v.last = Some(eval);
    }

    fn log(
        &mut self,
        step: u64,
        last: &BTreeMap<String, f64>,
        val: Option<&BTreeMap<String, f64>>,
    ) -> Result<(), ModelError> {
        let rate = (step - self.progress.start) as f64 * self.progress.tokens_per_step
            / self.progress.began.elapsed().as_secs_f64();
        self.metrics.append(&MetricsLine {
            phase: self.phase.into(),
            step,
            tokens_per_second: rate,
            train: last.clone(),
            val: val.cloned(),
        })
    }

    /// Records the step's progress (the state after `step` optimizer steps).
    fn advance(
        &mut self,
        cfg: &TrainConfig,
        dataset: &str,
        digest: &str,
        step: u64,
        last: &BTreeMap<String, f64>,
    ) {
        self.meta.step = step;
        self.meta.record = self.progress.record(cfg, dataset, digest, step, last);
    }

    /// One checkpoint, each file atomically: the state file (the commit point for resuming),
    /// then the served weights (the best evaluation's, or the latest), then the manifest with
    /// the weights' digest (the commit point for serving).
    fn commit(&mut self, vs: &nn::VarStore, opt: &AdamW) -> Result<(), ModelError> {
        self.metrics.sync()?;
        write_state(
            &state_path(self.dir, self.phase),
            vs,
            opt,
            self.best.as_deref(),
            &self.meta,
        )?;
        let served = self.dir.join(self.weights);
        match &self.best {
            Some(best) if self.best_dirty => write_named_tensors(best, &served)?,
            Some(_) => {}
            None => save_tensors(vs, &served)?,
        }
        self.best_dirty = false;
        let record = Some(self.meta.record.clone());
        let validation = self.meta.validation.clone();
        if self.phase == "vqvae" {
            self.manifest.vqvae = record;
            self.manifest.vqvae_validation = validation;
        } else {
            self.manifest.prior = record;
            self.manifest.prior_validation = validation;
        }
        self.manifest.record_file(self.dir, self.weights)?;
        write_manifest(self.dir, &self.manifest)?;
        let legacy = legacy_optim_path(self.dir, self.phase);
        if legacy.exists() {
            std::fs::remove_file(&legacy)
                .map_err(|e| ModelError::Io(format!("{}: {e}", legacy.display())))?;
        }
        self.committed = Some(self.meta.step);
        Ok(())
    }
}

/// The windows of one step's batch, drawn from the training windows only: a pure function of
/// (seed, step), so a resumed run draws exactly the batches the uninterrupted run would have
/// drawn. With every window in `train` (no validation split) these are the batches of
/// [`batch_indices`].
pub fn batch_windows(seed: u64, step: u64, batch: usize, train: &[usize]) -> Vec<usize> {
    batch_indices(seed, step, batch, train.len())
        .into_iter()
        .map(|i| train[i])
        .collect()
}

fn check_config(cfg: &TrainConfig, data: &TokenDataset) -> Result<(), ModelError> {
    if cfg.checkpoint_every == 0 || cfg.eval_every == 0 || cfg.batch_size == 0 {
        return Err(ModelError::Config(
            "checkpoint_every, eval_every and batch_size must be at least 1".into(),
        ));
    }
    if data.is_empty() {
        return Err(ModelError::Dataset("the dataset has no windows".into()));
    }
    Ok(())
}

/// Trains (or resumes training of) the VQ-VAE into `dir`, writing the state, the weights and the
/// manifest at every checkpoint. `manifest` describes the model; its `vqvae` record is filled in.
/// Batches come from the training windows only; every `eval_every` steps the held-out windows
/// are evaluated, and the weights of the lowest validation `total` are the ones served.
pub fn train_vqvae(
    data: &TokenDataset,
    dataset_name: &str,
    dataset_digest: &str,
    manifest: Manifest,
    cfg: &TrainConfig,
    dir: &Path,
) -> Result<Manifest, ModelError> {
    check_config(cfg, data)?;
    let device = Device::Cpu;
    let base = if dir.join(MANIFEST_FILE).exists() {
        let existing = read_manifest(dir)?;
        if existing.vqvae.is_some() || state_path(dir, "vqvae").exists() {
            if existing.shape != manifest.shape || existing.model != manifest.model {
                return Err(ModelError::Checkpoint(format!(
                    "{}: holds a different model; choose another --out to start fresh",
                    dir.display()
                )));
            }
            if existing.loss != manifest.loss {
                return Err(ModelError::Checkpoint(format!(
                    "{}: its training used other loss settings ({:?}, asked: {:?}); resume with \
                     the same ones or choose another --out",
                    dir.display(),
                    existing.loss,
                    manifest.loss
                )));
            }
            existing
        } else {
            manifest
        }
    } else {
        manifest
    };
    // Seeded initialization: a fresh run is reproducible from its seed (a resumed one loads it).
    tch::manual_seed(cfg.seed as i64);
    let (mut vs, mut model) = new_vqvae(&base, device);
    let mut opt = AdamW::new(&vs);
    let tokens_per_step = (cfg.batch_size * data.shape.tokens_per_window) as f64;
    let mut run = Run::open(
        "vqvae",
        dir,
        cfg,
        dataset_name,
        dataset_digest,
        base,
        &mut vs,
        &mut opt,
        tokens_per_step,
    )?;
    let (fraction, split_seed) = run.resolve_split(cfg.val_fraction, cfg.seed, None)?;
    let split = data.split(fraction, split_seed)?;
    run.init_validation(&split, fraction, split_seed, "total", cfg.eval_every);
    run.commit_if_ahead(&vs, &opt)?;
    let start = run.start();
    let loss_cfg = run.manifest.loss.clone();
    let bar = progress_bar(cfg, start, "vqvae");
    let k = run.manifest.model.codebook_size as i64;
    let mut last: BTreeMap<String, f64> = run.meta.record.final_losses.clone();
    let mut restarted_total = run.meta.restarted_codes;
    for step in start..cfg.steps {
        tch::manual_seed((cfg.seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)) as i64);
        let idx = batch_windows(cfg.seed, step, cfg.batch_size, &split.train);
        let (tokens, terminal) = batch_tensors(data, &idx, device);
        let l = model.losses(&tokens, &terminal, &loss_cfg, true);
        opt.zero_grad();
        l.total.backward();
        let grad_norm = opt.clip_and_step(cfg);
        restarted_total += l.restarted_codes;
        let done = step + 1;
        let evaluate = !split.validation.is_empty()
            && (done.is_multiple_of(cfg.eval_every) || done == cfg.steps);
        if done.is_multiple_of(50) || done == cfg.steps || evaluate {
            let (perplexity, used) = code_usage(&l.codes, k);
            let dead = model
                .codebook
                .ema_count
                .lt(loss_cfg.dead_code_threshold * 10.0)
                .sum(Kind::Int64)
                .int64_value(&[]);
            let rate = (done - start) as f64 * tokens_per_step
                / run.progress.began.elapsed().as_secs_f64();
            let decoder = l.decoder.named().into_iter().skip(1); // the VQ-VAE's own total first
            last = [("total", &l.total)]
                .into_iter()
                .chain(decoder)
                .map(|(k, v)| (k, v.double_value(&[])))
                .chain([
                    ("alignment", l.alignment.double_value(&[])),
                    ("commitment", l.commitment.double_value(&[])),
                    ("perplexity", perplexity),
                    ("codes_used_in_batch", used as f64),
                    ("near_dead_codes", dead as f64),
                    ("restarted_codes", restarted_total as f64),
                    ("grad_norm", grad_norm),
                ])
                .map(|(k, v)| (k.to_string(), v))
                .collect();
            let val = if evaluate {
                let v = eval_vqvae(&mut model, data, &split.validation, &loss_cfg);
                run.observe(done, &v, &vs);
                Some(v)
            } else {
                None
            };
            let val_text = val
                .as_ref()
                .map(|v| format!(" | val {:.4} rec {:.4}", v["total"], v["reconstruction"]))
                .unwrap_or_default();
            bar.set_message(format!(
                "loss {:.4} rec {:.4} align {:.4} commit {:.4} | ppl {:.1} used {used} dead {dead} | {:.0} tok/s{val_text}",
                last["total"], last["reconstruction"], last["alignment"], last["commitment"], perplexity, rate
            ));
            run.log(done, &last, val.as_ref())?;
        }
        bar.set_position(done);
        log_line(cfg, &bar, "vqvae", done, 250);
        if done.is_multiple_of(cfg.checkpoint_every) || done == cfg.steps {
            run.meta.restarted_codes = restarted_total;
            run.advance(cfg, dataset_name, dataset_digest, done, &last);
            run.commit(&vs, &opt)?;
        }
    }
    bar.finish();
    Ok(run.manifest)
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

/// Trains (or resumes) the prior of the checkpoint in `dir`, whose VQ-VAE must be trained, on
/// the codes the frozen (served) VQ-VAE assigns. It holds out the VQ-VAE's validation
/// trajectories (or, when the VQ-VAE had none, its own split) and serves the weights of the
/// lowest validation cross-entropy.
pub fn train_prior(
    data: &TokenDataset,
    dataset_name: &str,
    dataset_digest: &str,
    cfg: &TrainConfig,
    dir: &Path,
) -> Result<Manifest, ModelError> {
    check_config(cfg, data)?;
    let device = Device::Cpu;
    let manifest = read_manifest(dir)?;
    let Some(vq_record) = &manifest.vqvae else {
        return Err(ModelError::Checkpoint(format!(
            "{}: train the VQ-VAE first (no vqvae record)",
            dir.display()
        )));
    };
    if manifest.shape != data.shape {
        return Err(ModelError::Dataset(format!(
            "shape: the dataset's tokens {:?} differ from the checkpoint's {:?}",
            data.shape, manifest.shape
        )));
    }
    if let Some(step) = state_step(dir, "vqvae")? {
        if step > vq_record.steps {
            return Err(ModelError::Checkpoint(format!(
                "{}: the VQ-VAE's state is at step {step}, but {MANIFEST_FILE} records {}: its \
                 last checkpoint was interrupted; run the vqvae command again to complete it",
                relative(dir, &state_path(dir, "vqvae")),
                vq_record.steps
            )));
        }
    }
    verify_file(dir, &manifest, VQVAE_FILE)?;
    let vq_sha = file_record(&dir.join(VQVAE_FILE))?.sha256;
    let (mut vq_vs, vqvae) = new_vqvae(&manifest, device);
    load_tensors(&mut vq_vs, &dir.join(VQVAE_FILE))?;
    let k = manifest.model.codebook_size as i64;
    let inherited = manifest.vqvae_validation.as_ref().map(|v| v.split.clone());

    tch::manual_seed((cfg.seed ^ 0x5052_494F_5200_0000) as i64);
    let (mut vs, prior) = new_prior(&manifest, device);
    let mut opt = AdamW::new(&vs);
    let tokens_per_step = (cfg.batch_size * data.shape.tokens_per_window) as f64;
    let mut run = Run::open(
        "prior",
        dir,
        cfg,
        dataset_name,
        dataset_digest,
        manifest,
        &mut vs,
        &mut opt,
        tokens_per_step,
    )?;
    match &run.meta.vqvae_sha256 {
        Some(sha) if run.start() > 0 && *sha != vq_sha => {
            return Err(ModelError::Checkpoint(format!(
                "{VQVAE_FILE}: changed since this prior's training began ({} was trained on the \
                 codes of {sha}, the file is now {vq_sha}); train the prior into a new checkpoint",
                relative(dir, &state_path(dir, "prior"))
            )))
        }
        _ => run.meta.vqvae_sha256 = Some(vq_sha),
    }
    let (fraction, split_seed) =
        run.resolve_split(cfg.val_fraction, cfg.seed, inherited.as_ref())?;
    let split = data.split(fraction, split_seed)?;
    run.init_validation(
        &split,
        fraction,
        split_seed,
        "cross_entropy",
        cfg.eval_every,
    );
    run.commit_if_ahead(&vs, &opt)?;
    let (codes, states) = encode_windows(&vqvae, data);
    let pick = |windows: &[usize]| {
        let idx: Vec<i64> = windows.iter().map(|&w| w as i64).collect();
        let idx = Tensor::from_slice(&idx);
        (codes.index_select(0, &idx), states.index_select(0, &idx))
    };
    let (train_codes, _) = pick(&split.train);
    let marginal = marginal_cross_entropy(&train_codes, k);
    let (val_codes, val_states) = pick(&split.validation);

    let start = run.start();
    let bar = progress_bar(cfg, start, "prior");
    let mut last: BTreeMap<String, f64> = run.meta.record.final_losses.clone();
    for step in start..cfg.steps {
        tch::manual_seed((cfg.seed ^ step.wrapping_mul(0x2545_F491_4F6C_DD1D)) as i64);
        let idx: Vec<i64> = batch_windows(cfg.seed, step, cfg.batch_size, &split.train)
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
        let evaluate = !split.validation.is_empty()
            && (done.is_multiple_of(cfg.eval_every) || done == cfg.steps);
        if done.is_multiple_of(50) || done == cfg.steps || evaluate {
            let ce = loss.double_value(&[]);
            let rate = (done - start) as f64 * tokens_per_step
                / run.progress.began.elapsed().as_secs_f64();
            last = [
                ("cross_entropy".to_string(), ce),
                ("marginal_cross_entropy".to_string(), marginal),
            ]
            .into_iter()
            .collect();
            let val = if evaluate {
                let v: BTreeMap<String, f64> = [(
                    "cross_entropy".to_string(),
                    eval_prior(&prior, &val_codes, &val_states),
                )]
                .into_iter()
                .collect();
                run.observe(done, &v, &vs);
                Some(v)
            } else {
                None
            };
            let val_text = val
                .as_ref()
                .map(|v| format!(" | val ce {:.4}", v["cross_entropy"]))
                .unwrap_or_default();
            bar.set_message(format!(
                "ce {ce:.4} (code marginal {marginal:.4}) | {rate:.0} tok/s{val_text}"
            ));
            run.log(done, &last, val.as_ref())?;
        }
        bar.set_position(done);
        log_line(cfg, &bar, "prior", done, 250);
        if done.is_multiple_of(cfg.checkpoint_every) || done == cfg.steps {
            run.advance(cfg, dataset_name, dataset_digest, done, &last);
            run.commit(&vs, &opt)?;
        }
    }
    bar.finish();
    Ok(run.manifest)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Two AdamW steps, the first clipped, against the formulas in f64 (decoupled decay on the
    /// 2-D weight only).
    #[test]
    fn adamw_takes_the_clipped_decoupled_step_the_formulas_give() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w0 = [0.5f64, -0.25, 1.0, 0.75, -1.5, 0.125];
        let b0 = [0.2f64, -0.4];
        let lin = vs.root() / "lin";
        let w = lin.var_copy(
            "weight",
            &Tensor::from_slice(&w0.map(|x| x as f32)).view([2, 3]),
        );
        let b = lin.var_copy("bias", &Tensor::from_slice(&b0.map(|x| x as f32)));
        let cfg = TrainConfig::default();
        let mut opt = AdamW::new(&vs);
        // Gradients of Σ w·gw + Σ b·gb are gw and gb; the first pair's norm exceeds the clip.
        let steps: [([f64; 6], [f64; 2]); 2] = [
            ([3.0, -1.0, 0.5, 2.0, 0.0, -4.0], [1.0, 2.0]),
            ([0.1, 0.2, -0.3, 0.05, 0.0, 0.4], [-0.2, 0.1]),
        ];
        let mut params: Vec<f64> = w0.iter().chain(b0.iter()).copied().collect();
        let (mut m, mut v) = (vec![0.0; 8], vec![0.0; 8]);
        for (step, (gw, gb)) in steps.iter().enumerate() {
            opt.zero_grad();
            let loss = (&w * Tensor::from_slice(&gw.map(|x| x as f32)).view([2, 3]))
                .sum(Kind::Float)
                + (&b * Tensor::from_slice(&gb.map(|x| x as f32))).sum(Kind::Float);
            loss.backward();
            let norm = opt.clip_and_step(&cfg);

            let g: Vec<f64> = gw.iter().chain(gb.iter()).copied().collect();
            let want_norm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!(
                (norm - want_norm).abs() < 1e-5,
                "norm {norm}, want {want_norm}"
            );
            let scale = if want_norm > cfg.grad_clip {
                cfg.grad_clip / (want_norm + 1e-6)
            } else {
                1.0
            };
            let t = (step + 1) as f64;
            let (c1, c2) = (1.0 - cfg.beta1.powf(t), 1.0 - cfg.beta2.powf(t));
            for i in 0..8 {
                let gi = g[i] * scale;
                m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * gi;
                v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * gi * gi;
                if i < 6 {
                    params[i] *= 1.0 - cfg.learning_rate * cfg.weight_decay;
                }
                params[i] -= cfg.learning_rate * (m[i] / c1) / ((v[i] / c2).sqrt() + 1e-8);
            }
        }
        let got: Vec<f64> = [w.reshape([-1]), b.shallow_clone()]
            .iter()
            .flat_map(|t| Vec::<f64>::try_from(t.to_kind(Kind::Double)).unwrap())
            .collect();
        for (i, (g, want)) in got.iter().zip(params.iter()).enumerate() {
            assert!((g - want).abs() < 1e-6, "parameter {i}: {g}, want {want}");
        }
    }
}
