//! Checkpoint directories: `manifest.json` plus safetensors weight files (DESIGN.md).
//!
//! The loader trusts nothing: the manifest is validated field by field, and the tensors are
//! checked against the networks the manifest describes; the first mismatch is reported by name.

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
/// Optimizer moments for resuming training; not needed to serve, not shipped.
pub const TRAIN_STATE_DIR: &str = "train-state";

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
    pub tokens_per_second: f64,
    pub wall_seconds: f64,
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
    /// Precision the server runs this checkpoint at unless told otherwise.
    #[serde(default)]
    pub precision: crate::inference::Precision,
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
        self.normalization.validate(s.obs_dim, s.act_dim)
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
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("dir", &self.dir)
            .field("manifest", &self.manifest)
            .finish()
    }
}

/// Writes named tensors; safetensors wants them contiguous and on the CPU.
pub fn save_tensors(vs: &nn::VarStore, path: &Path) -> Result<(), ModelError> {
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, v)| (k, v.to_device(Device::Cpu).contiguous()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    Tensor::write_safetensors(&named, path)
        .map_err(|e| ModelError::Io(format!("{}: cannot write weights: {e}", path.display())))
}

/// Loads a weight file into a VarStore whose variables are already created, checking that the
/// file holds exactly those names with exactly those shapes.
pub fn load_tensors(vs: &mut nn::VarStore, path: &Path) -> Result<(), ModelError> {
    let file = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let loaded = Tensor::read_safetensors(path).map_err(|e| {
        ModelError::Checkpoint(format!(
            "{file}: unreadable weight file (truncated or corrupt?): {e}"
        ))
    })?;
    let mut loaded: BTreeMap<String, Tensor> = loaded.into_iter().collect();
    let expected = vs.variables();
    let mut names: Vec<&String> = expected.keys().collect();
    names.sort();
    for name in names {
        let target = &expected[name];
        let Some(t) = loaded.remove(name) else {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {name} is missing"
            )));
        };
        if t.size() != target.size() {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {name} has shape {:?}, the manifest's model needs {:?}",
                t.size(),
                target.size()
            )));
        }
        if t.kind() != Kind::Float {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {name} is {:?}, expected float32",
                t.kind()
            )));
        }
        let finite = t.isfinite().all().int64_value(&[]) == 1;
        if !finite {
            return Err(ModelError::Checkpoint(format!(
                "{file}: tensor {name} contains NaN or Inf"
            )));
        }
        tch::no_grad(|| target.shallow_clone().copy_(&t.to_device(target.device())));
    }
    if let Some(extra) = loaded.keys().next() {
        return Err(ModelError::Checkpoint(format!(
            "{file}: unexpected tensor {extra} (not in the manifest's model)"
        )));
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

pub fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<(), ModelError> {
    std::fs::create_dir_all(dir).map_err(|e| ModelError::Io(format!("{}: {e}", dir.display())))?;
    let text = serde_json::to_string_pretty(manifest).map_err(|e| ModelError::Io(e.to_string()))?;
    let path = dir.join(MANIFEST_FILE);
    std::fs::write(&path, text + "\n")
        .map_err(|e| ModelError::Io(format!("{}: {e}", path.display())))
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
        let (mut vqvae_vs, vqvae) = new_vqvae(&manifest, device);
        load_tensors(&mut vqvae_vs, &dir.join(VQVAE_FILE))?;
        let (mut prior_vs, prior) = new_prior(&manifest, device);
        load_tensors(&mut prior_vs, &dir.join(PRIOR_FILE))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            vqvae_vs,
            vqvae,
            prior_vs,
            prior,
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
        })
    }

    pub fn save(&self, dir: &Path) -> Result<(), ModelError> {
        write_manifest(dir, &self.manifest)?;
        save_tensors(&self.vqvae_vs, &dir.join(VQVAE_FILE))?;
        save_tensors(&self.prior_vs, &dir.join(PRIOR_FILE))
    }

    /// SHA-256 over the manifest and both weight files: the identity a server reports.
    pub fn digest(&self) -> Result<String, ModelError> {
        let mut h = Sha256::new();
        for f in [MANIFEST_FILE, VQVAE_FILE, PRIOR_FILE] {
            let p = self.dir.join(f);
            h.update(
                std::fs::read(&p).map_err(|e| ModelError::Io(format!("{}: {e}", p.display())))?,
            );
        }
        Ok(format!("sha256:{:x}", h.finalize()))
    }
}
