//! Checkpoint directories: `manifest.json` plus safetensors weight files (DESIGN.md).
//!
//! The loader trusts nothing: the manifest is validated field by field, and the tensors are
//! checked against the networks the manifest describes; the first mismatch is reported by name.
//!
//! Every file is written atomically ([`write_atomic`]: a `.NAME.partial` file in the same
//! directory, fsync, rename, fsync of the directory), and the manifest is written last, recording
//! the SHA-256 of each weight file it names ([`Manifest::files`]). A process killed at any point
//! therefore leaves every file under its final name complete, and a weight file that a later,
//! interrupted checkpoint replaced before its manifest is caught by its digest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{nn, Device, Kind, Tensor};

use crate::config::{EnvConfig, ModelConfig, TokenShape};
use crate::dataset::Normalizer;
use crate::prior::Prior;
use crate::vqvae::{VqLossConfig, VqVae};
use crate::ModelError;

pub const FORMAT: &str = "lmap-checkpoint";
pub const FORMAT_VERSION: u32 = 1;
pub const VQVAE_FILE: &str = "vqvae.safetensors";
pub const PRIOR_FILE: &str = "prior.safetensors";
pub const MANIFEST_FILE: &str = "manifest.json";
/// The training state for resuming (latest weights, optimizer moments, best weights, progress);
/// not needed to serve, not shipped.
pub const TRAIN_STATE_DIR: &str = "train-state";
/// One JSON object per logged training step, appended across resumes.
pub const METRICS_FILE: &str = "metrics.jsonl";
/// Suffix of the temporary file an atomic write renames into place; one left behind is an
/// interrupted write, never read.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// How one network was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingRecord {
    pub dataset: String,
    pub dataset_digest: String,
    pub steps: u64,
    pub seed: u64,
    pub batch_size: usize,
    pub learning_rate: f64,
    /// The last logged value of every loss term.
    pub final_losses: BTreeMap<String, f64>,
    /// Training throughput of the last invocation (a resumed run's own rate).
    pub tokens_per_second: f64,
    /// Wall-clock seconds that training the recorded steps took, summed over the invocations
    /// that resumed it.
    pub wall_seconds: f64,
    /// CPU seconds of the same (every thread of the process; 0 in checkpoints from before it was
    /// recorded, and then left out when the manifest is written again, so that a rewrite does not
    /// claim a measurement). On a shared machine the wall-clock depends on the other jobs; this
    /// does not, so it is the compute budget the equal-compute baselines get
    /// (`baselines/run_queue.sh`).
    #[serde(default, skip_serializing_if = "not_recorded")]
    pub cpu_seconds: f64,
}

fn not_recorded(seconds: &f64) -> bool {
    *seconds == 0.0
}

/// The whole trajectories held out from training (chosen by a seeded shuffle).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitRecord {
    /// Requested fraction of the trajectories.
    pub fraction: f64,
    /// Seed of the shuffle that picked them.
    pub seed: u64,
    /// Trajectories held out, of all trajectories in the dataset.
    pub trajectories: usize,
    pub total_trajectories: usize,
    /// Windows of the held-out trajectories (never in a training batch), of all windows.
    pub windows: usize,
    pub total_windows: usize,
}

/// The validation losses of one evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub step: u64,
    pub losses: BTreeMap<String, f64>,
}

/// Validation of one network: its split, and the evaluation whose weights are served.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationRecord {
    pub split: SplitRecord,
    /// The validation loss that selects the served weights (`total` for the VQ-VAE,
    /// `cross_entropy` for the prior).
    pub metric: String,
    pub eval_every: u64,
    /// The evaluation with the lowest `metric`: the weights file holds that step's weights.
    /// `None` until the first evaluation (the latest weights are served until then).
    pub best: Option<Evaluation>,
    /// The most recent evaluation.
    pub last: Option<Evaluation>,
}

/// What the manifest knows of a weight file it names: the file must have exactly these bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    pub sha256: String,
    pub bytes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub env: EnvConfig,
    pub shape: TokenShape,
    pub model: ModelConfig,
    pub loss: VqLossConfig,
    pub normalization: Normalizer,
    pub vqvae: Option<TrainingRecord>,
    pub prior: Option<TrainingRecord>,
    /// Free text: where the data came from, what the model is for.
    #[serde(default)]
    pub notes: String,
    /// Precision the model was validated at (its model card's measurements), not the precision
    /// the CPU must run: the server's `precision = auto` (its default) picks f32 or bf16 by the
    /// CPU and a warm-up measurement ([`crate::precision`]), and f32, the reference, is always
    /// valid. Absent in a manifest: f32.
    #[serde(default)]
    pub precision: crate::inference::Precision,
    /// Validation of the VQ-VAE (absent when trained without a validation split).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vqvae_validation: Option<ValidationRecord>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prior_validation: Option<ValidationRecord>,
    /// Digest of each weight file, written with them (checked on load). Manifests written before
    /// this field (the shipped zoo) have none, and their files are checked by content only.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub files: BTreeMap<String, FileRecord>,
    /// Set when the weights were imported from another implementation (`lmap-train
    /// import-official`): where they came from, and the planner setting that reproduces it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub import: Option<crate::official::ImportRecord>,
    /// The planner settings this model's episodes get by default, over the server's `[planner]`
    /// section (serialized `PlannerConfig` names, applied by `PlannerConfig::overlay`): what the
    /// model was validated with, e.g. `{"support_penalty": 3.0, "support_measure": "prior"}`, or
    /// `{"compat": "official"}` for an imported official checkpoint. A request's overrides
    /// still win. `lmap-train planner-defaults` writes it.
    #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub planner: serde_json::Map<String, serde_json::Value>,
    /// The decoder ensemble trained on this VQ-VAE (`lmap-train ensemble`), absent without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble: Option<crate::ensemble::EnsembleRecord>,
    /// Set when the decoder's returns were refitted to an in-sample value (`lmap-train
    /// fit-returns`): from which checkpoint, how, and what it changed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fitted_returns: Option<crate::fitted_returns::FittedReturnsRecord>,
}

impl Manifest {
    pub fn new(
        env: EnvConfig,
        shape: TokenShape,
        model: ModelConfig,
        loss: VqLossConfig,
        normalization: Normalizer,
    ) -> Self {
        Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            env,
            shape,
            model,
            loss,
            normalization,
            vqvae: None,
            prior: None,
            notes: String::new(),
            precision: Default::default(),
            vqvae_validation: None,
            prior_validation: None,
            files: BTreeMap::new(),
            import: None,
            planner: serde_json::Map::new(),
            ensemble: None,
            fitted_returns: None,
        }
    }

    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Checkpoint(m));
        if self.format != FORMAT {
            return bad(format!("format: {:?}, expected {FORMAT:?}", self.format));
        }
        if self.format_version != FORMAT_VERSION {
            return bad(format!(
                "format_version: {}, this build reads {FORMAT_VERSION}",
                self.format_version
            ));
        }
        self.env
            .validate()
            .map_err(|e| ModelError::Checkpoint(format!("env.{e}")))?;
        self.model
            .validate()
            .map_err(|e| ModelError::Checkpoint(format!("model.{e}")))?;
        let s = self.shape;
        if s.obs_dim == 0 || s.act_dim == 0 {
            return bad("shape.obs_dim: observation and action sizes must be at least 1".into());
        }
        if s.macro_len != self.env.macro_len {
            return bad(format!(
                "shape.macro_len: {} but env.macro_len is {}",
                s.macro_len, self.env.macro_len
            ));
        }
        if s.tokens_per_window != self.env.tokens_per_window {
            return bad(format!(
                "shape.tokens_per_window: {} but env.tokens_per_window is {}",
                s.tokens_per_window, self.env.tokens_per_window
            ));
        }
        for (name, f) in &self.files {
            if ![VQVAE_FILE, PRIOR_FILE, crate::ensemble::ENSEMBLE_FILE].contains(&name.as_str()) {
                return bad(format!("files.{name}: not a weight file of a checkpoint"));
            }
            if !f.sha256.starts_with("sha256:") {
                return bad(format!(
                    "files.{name}.sha256: {:?} is not a sha256 digest",
                    f.sha256
                ));
            }
        }
        self.normalization.validate(s.obs_dim, s.act_dim)?;
        self.planner_defaults().map(|_| ())
    }

    /// The planner settings of this model's episodes over the planner defaults (their sample
    /// sizes capped at the codebook): every key of `planner` known and parsing, the result in
    /// range for this model. The server applies the same keys over its own `[planner]` section;
    /// the first two checks do not depend on that base.
    pub fn planner_defaults(&self) -> Result<lmap_planner::PlannerConfig, ModelError> {
        let spec = lmap_planner::ModelSpec {
            obs_dim: self.shape.obs_dim,
            act_dim: self.shape.act_dim,
            macro_len: self.shape.macro_len,
            codebook_size: self.model.codebook_size,
        };
        // The defaults' sample sizes shrunk to a small codebook, so that only the section's own
        // values can be out of range for this model.
        let k = self.model.codebook_size.max(1) as u32;
        let base = lmap_planner::PlannerConfig::default();
        let base = lmap_planner::PlannerConfig {
            root_candidates: base.root_candidates.min(k),
            codes_per_state: base.codes_per_state.min(k),
            ..base
        };
        let c = base
            .overlay(&self.planner)
            .map_err(|e| ModelError::Checkpoint(format!("planner.{}: {}", e.key, e.reason)))?;
        c.validate(&spec)
            .map_err(|e| ModelError::Checkpoint(format!("planner: {e}")))?;
        if c.support_measure == lmap_planner::SupportMeasure::Ensemble && self.ensemble.is_none() {
            return Err(ModelError::Checkpoint(
                "planner.support_measure: ensemble, but the manifest records no decoder ensemble \
                 (train one with lmap-train ensemble first)"
                    .into(),
            ));
        }
        if let Some(e) = &self.ensemble {
            if e.extra_heads == 0 {
                return Err(ModelError::Checkpoint(
                    "ensemble.extra_heads: 0; a decoder ensemble has at least one extra head"
                        .into(),
                ));
            }
        }
        Ok(c)
    }

    /// Records `dir/name`'s digest, after it was written and before the manifest is.
    pub fn record_file(&mut self, dir: &Path, name: &str) -> Result<(), ModelError> {
        let record = file_record(&dir.join(name))?;
        self.files.insert(name.to_string(), record);
        Ok(())
    }
}

/// A loaded checkpoint: the manifest and both networks with their weights.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub vqvae_vs: nn::VarStore,
    pub vqvae: VqVae,
    pub prior_vs: nn::VarStore,
    pub prior: Prior,
    /// The decoder ensemble's extra heads (empty without one).
    pub heads: Vec<crate::ensemble::Head>,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("dir", &self.dir)
            .field("manifest", &self.manifest)
            .finish()
    }
}

/// The temporary name an atomic write of `path` goes through: `.NAME.partial` beside it.
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}{PARTIAL_SUFFIX}"))
}

fn io_err(path: &Path, what: &str, e: impl std::fmt::Display) -> ModelError {
    ModelError::Io(format!("{}: {what}: {e}", path.display()))
}

/// Writes `path` atomically: `write` fills the temporary file beside it, which is then synced
/// and renamed over `path`, and the directory synced. A process killed at any point leaves
/// either the old file or the new one under `path`, never a mix (a `.NAME.partial` may be
/// left behind; nothing reads it).
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), ModelError>,
) -> Result<(), ModelError> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, "cannot create", e))?;
    let tmp = partial_path(path);
    write(&tmp)?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(|e| io_err(&tmp, "cannot sync", e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, "cannot rename into place", e))?;
    // The rename is durable once the directory entry is.
    std::fs::File::open(&dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| io_err(&dir, "cannot sync", e))
}

/// Writes bytes atomically (see [`write_atomic`]).
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    write_atomic(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| io_err(tmp, "cannot write", e))
    })
}

/// Writes named tensors atomically as safetensors (sorted by name; CPU, contiguous).
pub fn write_named_tensors(named: &[(String, Tensor)], path: &Path) -> Result<(), ModelError> {
    let mut named: Vec<(String, Tensor)> = named
        .iter()
        .map(|(k, v)| (k.clone(), v.to_device(Device::Cpu).contiguous()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    write_atomic(path, |tmp| {
        Tensor::write_safetensors(&named, tmp)
            .map_err(|e| ModelError::Io(format!("{}: cannot write weights: {e}", path.display())))
    })
}

/// Writes a VarStore's tensors atomically; safetensors wants them contiguous and on the CPU.
pub fn save_tensors(vs: &nn::VarStore, path: &Path) -> Result<(), ModelError> {
    let named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    write_named_tensors(&named, path)
}

/// SHA-256 and size of a file.
pub fn file_record(path: &Path) -> Result<FileRecord, ModelError> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, "cannot read", e))?;
    Ok(FileRecord {
        sha256: format!("sha256:{:x}", Sha256::digest(&bytes)),
        bytes: bytes.len() as u64,
    })
}

/// Temporary files of interrupted writes (`.NAME.partial`) in a checkpoint directory and its
/// `train-state/`.
pub fn partial_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for d in [dir.to_path_buf(), dir.join(TRAIN_STATE_DIR)] {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.ends_with(PARTIAL_SUFFIX) {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

/// Checks that `dir/name` has the bytes the manifest recorded for it (when it recorded any).
pub fn verify_file(dir: &Path, manifest: &Manifest, name: &str) -> Result<(), ModelError> {
    let path = dir.join(name);
    if !path.exists() {
        return Err(ModelError::Checkpoint(format!(
            "{name}: missing (the manifest records a trained network but its weights are absent)"
        )));
    }
    let Some(want) = manifest.files.get(name) else {
        return Ok(());
    };
    let got = file_record(&path)?;
    if &got != want {
        return Err(ModelError::Checkpoint(format!(
            "{name}: its contents ({}, {} bytes) are not the ones {MANIFEST_FILE} records ({}, {} bytes): \
             a checkpoint was interrupted after writing the weights and before its manifest; \
             run the same training command again to complete it",
            got.sha256, got.bytes, want.sha256, want.bytes
        )));
    }
    Ok(())
}

/// Loads a weight file into a VarStore whose variables are already created, checking that the
/// file holds exactly those names with exactly those shapes.
pub fn load_tensors(vs: &mut nn::VarStore, path: &Path) -> Result<(), ModelError> {
    let file = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let loaded = read_named_tensors(path, "weight file")?;
    copy_named(vs, &loaded, "", &file, true)
}

/// Reads every tensor of a safetensors file; a truncated or corrupt file is named.
pub fn read_named_tensors(path: &Path, what: &str) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let mut file = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    if path
        .parent()
        .and_then(|p| p.file_name())
        .is_some_and(|d| d == TRAIN_STATE_DIR)
    {
        file = format!("{TRAIN_STATE_DIR}/{file}");
    }
    if !path.exists() {
        return Err(ModelError::Checkpoint(format!("{file}: missing {what}")));
    }
    let loaded = Tensor::read_safetensors(path).map_err(|e| {
        ModelError::Checkpoint(format!(
            "{file}: unreadable {what} (truncated or corrupt?): {e}"
        ))
    })?;
    Ok(loaded.into_iter().collect())
}

/// Copies the tensors named `prefix + variable` of `loaded` into the VarStore's variables,
/// checking presence, shape, kind and finiteness; with `exact`, a tensor under `prefix` that is
/// no variable is an error too. `file` names the source in errors.
pub fn copy_named(
    vs: &mut nn::VarStore,
    loaded: &BTreeMap<String, Tensor>,
    prefix: &str,
    file: &str,
    exact: bool,
) -> Result<(), ModelError> {
    let expected = vs.variables();
    let mut names: Vec<&String> = expected.keys().collect();
    names.sort();
    for name in names {
        let target = &expected[name];
        let key = format!("{prefix}{name}");
        let Some(t) = loaded.get(&key) else {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {key} is missing"
            )));
        };
        if t.size() != target.size() {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {key} has shape {:?}, the manifest's model needs {:?}",
                t.size(),
                target.size()
            )));
        }
        if t.kind() != Kind::Float {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {key} is {:?}, expected float32",
                t.kind()
            )));
        }
        let finite = t.isfinite().all().int64_value(&[]) == 1;
        if !finite {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {key} contains NaN or Inf"
            )));
        }
        tch::no_grad(|| target.shallow_clone().copy_(&t.to_device(target.device())));
    }
    if exact {
        let extra = loaded.keys().find(|k| {
            k.strip_prefix(prefix)
                .is_some_and(|name| !expected.contains_key(name))
        });
        if let Some(extra) = extra {
            return Err(ModelError::Checkpoint(format!(
                "{file}: unexpected tensor {extra} (not in the manifest's model)"
            )));
        }
    }
    Ok(())
}

pub fn read_manifest(dir: &Path) -> Result<Manifest, ModelError> {
    let path = dir.join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| ModelError::Checkpoint(format!("{}: {e}", path.display())))?;
    let manifest: Manifest = serde_json::from_str(&text)
        .map_err(|e| ModelError::Checkpoint(format!("{MANIFEST_FILE}: {e}")))?;
    manifest.validate()?;
    Ok(manifest)
}

/// Writes the manifest atomically. Write it after the weight files it names (their digests
/// recorded with [`Manifest::record_file`]): then it never names weights that are incomplete.
pub fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), ModelError> {
    let text = serde_json::to_string_pretty(manifest).map_err(|e| ModelError::Io(e.to_string()))?;
    write_bytes_atomic(&dir.join(MANIFEST_FILE), (text + "\n").as_bytes())
}

/// Float32 parameters of the VQ-VAE and of the prior that `shape` and `model` describe, from
/// the sizes alone (every variable of [`VqVae::new`] and [`Prior::new`], ema buffers included);
/// saturating, so that absurd sizes give a count no file can hold.
pub fn parameter_counts(shape: TokenShape, model: &ModelConfig) -> (u128, u128) {
    let n = |v: usize| v as u128;
    let (e, t, k, d, o) = (
        n(model.width),
        n(shape.tokens_per_window),
        n(model.codebook_size),
        n(model.code_dim),
        n(shape.obs_dim),
    );
    let mul = |a: u128, b: u128| a.saturating_mul(b);
    // A linear layer with bias; a block: two layer norms, qkv (3E), proj, fc (4E), out.
    let linear = |i: u128, out: u128| mul(i, out).saturating_add(out);
    let block = mul(mul(12, e), e).saturating_add(mul(13, e));
    let blocks = |layers: usize| mul(n(layers), block);
    let vqvae = [
        linear(n(shape.input_dim()), e),
        mul(t, e),
        blocks(model.encoder_layers),
        linear(e, d),
        mul(mul(2, k), d).saturating_add(k),
        linear(o.saturating_add(d), e),
        mul(t, e),
        blocks(model.decoder_layers),
        mul(2, e),
        linear(e, n(shape.output_dim())),
    ];
    let prior = [
        mul(k, e),
        mul(t, e),
        linear(o, e),
        blocks(model.prior_layers),
        mul(2, e),
        mul(e, k),
    ];
    let sum = |v: &[u128]| v.iter().fold(0u128, |a, &b| a.saturating_add(b));
    (sum(&vqvae), sum(&prior))
}

/// Checks, before the network is built, that the tensors read from `name` come near the
/// `parameters` values the manifest's network needs: a manifest describing a model far larger
/// than its weights is rejected without allocating it (at most 4× the values read and a million
/// more are built, so that a near miss still gets [`copy_named`]'s message naming the tensor).
fn check_weights_size(
    name: &str,
    network: &str,
    parameters: u128,
    loaded: &BTreeMap<String, Tensor>,
) -> Result<(), ModelError> {
    let values: u128 = loaded.values().map(|t| t.numel() as u128).sum();
    if parameters > values.saturating_mul(4).saturating_add(1 << 20) {
        return Err(ModelError::Checkpoint(format!(
            "{name}: its {values} values cannot hold the manifest's {network} ({parameters} \
             parameters); the manifest's model sizes and the weights do not belong together"
        )));
    }
    Ok(())
}

/// Builds the VQ-VAE the manifest describes, in a fresh VarStore.
pub fn new_vqvae(manifest: &Manifest, device: Device) -> (nn::VarStore, VqVae) {
    let vs = nn::VarStore::new(device);
    let model = VqVae::new(&vs.root(), manifest.shape, &manifest.model);
    (vs, model)
}

pub fn new_prior(manifest: &Manifest, device: Device) -> (nn::VarStore, Prior) {
    let vs = nn::VarStore::new(device);
    let model = Prior::new(&vs.root(), manifest.shape, &manifest.model);
    (vs, model)
}

impl Checkpoint {
    /// Loads a complete checkpoint (both networks trained).
    pub fn load(dir: &Path, device: Device) -> Result<Self, ModelError> {
        let manifest = read_manifest(dir)?;
        if manifest.vqvae.is_none() {
            return Err(ModelError::Checkpoint(
                "vqvae: the manifest records no trained VQ-VAE".into(),
            ));
        }
        if manifest.prior.is_none() {
            return Err(ModelError::Checkpoint(
                "prior: the manifest records no trained prior".into(),
            ));
        }
        verify_file(dir, &manifest, VQVAE_FILE)?;
        verify_file(dir, &manifest, PRIOR_FILE)?;
        // The files first (their size bounds what reading them allocates), then the networks,
        // only when the files can hold them.
        let vqvae_tensors = read_named_tensors(&dir.join(VQVAE_FILE), "weight file")?;
        let prior_tensors = read_named_tensors(&dir.join(PRIOR_FILE), "weight file")?;
        let (vqvae_parameters, prior_parameters) =
            parameter_counts(manifest.shape, &manifest.model);
        check_weights_size(VQVAE_FILE, "VQ-VAE", vqvae_parameters, &vqvae_tensors)?;
        check_weights_size(PRIOR_FILE, "prior", prior_parameters, &prior_tensors)?;
        let (mut vqvae_vs, vqvae) = new_vqvae(&manifest, device);
        copy_named(&mut vqvae_vs, &vqvae_tensors, "", VQVAE_FILE, true)?;
        let (mut prior_vs, prior) = new_prior(&manifest, device);
        copy_named(&mut prior_vs, &prior_tensors, "", PRIOR_FILE, true)?;
        let heads = crate::ensemble::load_heads(dir, &manifest, &vqvae_tensors, device)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            vqvae_vs,
            vqvae,
            prior_vs,
            prior,
            heads,
        })
    }

    /// Freshly initialized (untrained) networks for a manifest: for benchmarks, whose cost does not
    /// depend on the weights.
    pub fn untrained(manifest: Manifest, device: Device) -> Result<Self, ModelError> {
        manifest.validate()?;
        let (vqvae_vs, vqvae) = new_vqvae(&manifest, device);
        let (prior_vs, prior) = new_prior(&manifest, device);
        Ok(Self {
            dir: PathBuf::new(),
            manifest,
            vqvae_vs,
            vqvae,
            prior_vs,
            prior,
            heads: Vec::new(),
        })
    }

    /// Writes the checkpoint to `dir`: both weight files, then the manifest with their digests
    /// (each atomically; a killed save leaves no manifest naming weights that are not complete).
    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        let mut manifest = self.manifest.clone();
        save_tensors(&self.vqvae_vs, &dir.join(VQVAE_FILE))?;
        save_tensors(&self.prior_vs, &dir.join(PRIOR_FILE))?;
        manifest.record_file(dir, VQVAE_FILE)?;
        manifest.record_file(dir, PRIOR_FILE)?;
        if !self.heads.is_empty() {
            crate::ensemble::save_heads(&self.heads, &dir.join(crate::ensemble::ENSEMBLE_FILE))?;
            manifest.record_file(dir, crate::ensemble::ENSEMBLE_FILE)?;
        }
        write_manifest(dir, &manifest)
    }

    /// SHA-256 over the manifest and the weight files (the ensemble's too, when it has one): the
    /// identity a server reports.
    pub fn digest(&self) -> Result<String, ModelError> {
        let mut h = Sha256::new();
        let ensemble = self
            .manifest
            .ensemble
            .is_some()
            .then_some(crate::ensemble::ENSEMBLE_FILE);
        for f in [MANIFEST_FILE, VQVAE_FILE, PRIOR_FILE]
            .into_iter()
            .chain(ensemble)
        {
            let p = self.dir.join(f);
            h.update(
                std::fs::read(&p).map_err(|e| ModelError::Io(format!("{}: {e}", p.display())))?,
            );
        }
        Ok(format!("sha256:{:x}", h.finalize()))
    }
}
