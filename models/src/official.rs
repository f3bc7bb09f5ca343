//! Import of checkpoints written by the official L-MAP code (github.com/BaitingLuo/L-MAP).
//!
//! The official trainers save `torch.save(model.state_dict(), path)`: `state_{epoch}.pt` holds the
//! VQ-VAE (`VQContinuousVAE`, its tensors under `model.`), `prior_state_{epoch}.pt` the prior
//! (`TransformerPrior`). Both are PyTorch zip archives of a pickled `OrderedDict[str, Tensor]`,
//! which [`crate::torch_file`] reads without Python ([`StateDict::read`]).
//!
//! Every official tensor is mapped to an lmap variable by name ([`vqvae_mapping`],
//! [`prior_mapping`]); a missing, unexpected or misshapen tensor is refused with its name. The
//! networks compute the same functions (checked against the official code's outputs by
//! `models/tests/official_import.rs`):
//! - the official attention has separate `query`, `key`, `value` Linears; lmap's block has one
//!   fused `qkv` Linear whose rows are `[query; key; value]`;
//! - the official VQ-VAE has one `pos_emb` shared by its encoder and decoder; lmap has one each
//!   (both get the official table). The official tables have `subsampled_sequence_length` rows
//!   (6 for locomotion) of which only the first `T` (tokens per window) are ever read;
//! - the official `mlp.0` / `mlp.2` are lmap's `fc` / `out`, `latent_mixing` is `mix`,
//!   `cast_embed` is `cast`, `ln_f` is `ln`;
//! - the official causal-mask buffers (`attn.mask`) are checked to be causal and dropped (lmap's
//!   attention is causal by construction).
//!
//! The official planner normalises with statistics it recomputes from the D4RL dataset at load
//! time ([`official_normalizer`]); the import records them in the manifest.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::checkpoint::{copy_named, file_record, Checkpoint, Manifest, TrainingRecord};
use crate::config::{EnvConfig, ModelConfig, TokenShape};
use crate::dataset::{returns_to_go, Normalizer, RawDataset};
use crate::vqvae::{Alignment, VqLossConfig};
use crate::ModelError;

/// The repository the importer reads the checkpoints of.
pub const OFFICIAL_REPOSITORY: &str = "BaitingLuo/L-MAP";

/// Period of the time-outs the official `qlearning_dataset_with_timeouts` synthesises when a
/// file has none (every 1000 steps of a run without a terminal, whatever the family).
pub const OFFICIAL_TIMEOUT_EVERY: usize = 1000;

/// A family of `config/vqvae.py` (the base config and the entries that override it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// The base config: hopper, walker2d, halfcheetah (and Currency/HIV, which have no entry).
    Base,
    /// pen, hammer, door, relocate (-human/-cloned/-expert-v0).
    Adroit,
    /// The AntMaze datasets.
    AntMaze,
}

impl Family {
    pub fn parse(name: &str) -> Result<Self, ModelError> {
        match name {
            "base" | "locomotion" => Ok(Self::Base),
            "adroit" => Ok(Self::Adroit),
            "antmaze" => Ok(Self::AntMaze),
            other => Err(ModelError::Config(format!(
                "family: unknown {other:?} (expected base, adroit or antmaze)"
            ))),
        }
    }

    /// The family whose config entry the official code picks for a D4RL dataset name.
    pub fn for_env(env_id: &str) -> Result<Self, ModelError> {
        let id = env_id.to_ascii_lowercase();
        if id.contains("antmaze") {
            return Ok(Self::AntMaze);
        }
        // config/vqvae.py spells the hammer-expert key `human_expert_v0`, so hammer-expert-v0
        // gets the base config (reference §2.9).
        if id.contains("hammer-expert") {
            return Ok(Self::Base);
        }
        let adroit = ["pen", "hammer", "door", "relocate"]
            .iter()
            .any(|t| id.starts_with(&format!("{t}-")) || id.contains(&format!("/{t}-")));
        if adroit {
            return Ok(Self::Adroit);
        }
        if ["hopper", "walker", "halfcheetah", "currency", "hiv"]
            .iter()
            .any(|t| id.contains(t))
        {
            return Ok(Self::Base);
        }
        Err(ModelError::Config(format!(
            "env_id: {env_id:?} belongs to no family of the official config/vqvae.py \
             (hopper, walker2d, halfcheetah, currency, hiv, pen, hammer, door, relocate, antmaze); \
             name one with --family"
        )))
    }
}

/// The official config values of one family (`config/vqvae.py`, reference §2.9).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FamilyConfig {
    pub family: Family,
    /// Env steps per training window; the position tables have this many rows.
    pub subsampled_sequence_length: usize,
    pub macro_len: usize,
    pub discount: f32,
    pub termination_penalty: Option<f32>,
    pub max_path_length: usize,
    /// Whether observations, actions and values are z-scored (false for AntMaze).
    pub normalize: bool,
    /// The networks' sizes (width = n_embd × n_head).
    pub model: ModelConfig,
}

impl FamilyConfig {
    pub fn of(family: Family, env_id: &str) -> Self {
        let mut model = ModelConfig::paper();
        let id = env_id.to_ascii_lowercase();
        let (sub, discount, penalty, max_len, normalize) = match family {
            Family::Base => (6, 0.99, Some(-1000.0), 1000, true),
            Family::Adroit => (
                16,
                0.99,
                None,
                if id.contains("pen") { 100 } else { 200 },
                true,
            ),
            Family::AntMaze => {
                model.codebook_size = 8192;
                (16, 0.998, None, 1001, false)
            }
        };
        Self {
            family,
            subsampled_sequence_length: sub,
            macro_len: 3,
            discount,
            termination_penalty: penalty,
            max_path_length: max_len,
            normalize,
            model,
        }
    }

    /// Tokens per window: `subsampled_sequence_length // macro_len` (2 base, 5 Adroit/AntMaze).
    pub fn tokens_per_window(&self) -> usize {
        self.subsampled_sequence_length / self.macro_len
    }

    pub fn env(&self, env_id: &str) -> EnvConfig {
        EnvConfig {
            env_id: env_id.to_string(),
            macro_len: self.macro_len,
            tokens_per_window: self.tokens_per_window(),
            discount: self.discount,
            termination_penalty: self.termination_penalty,
            max_path_length: self.max_path_length,
        }
    }
}

/// Where an imported checkpoint came from; recorded in its manifest (`import`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImportRecord {
    /// `BaitingLuo/L-MAP`.
    pub source: String,
    pub family: Family,
    /// The VQ-VAE file's name and digest (`state_{epoch}.pt`).
    pub vqvae_file: String,
    pub vqvae_sha256: String,
    /// The prior file's name and digest (`prior_state_{epoch}.pt`).
    pub prior_file: String,
    pub prior_sha256: String,
    /// Rows of the official position tables (only the first tokens_per_window are used).
    pub position_rows: usize,
    /// Where the normalisation statistics came from (the dataset, or a statistics file).
    pub normalization_source: String,
}

/// How to import.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// The environment id recorded in the manifest (a D4RL name, or an lmap environment).
    pub env_id: String,
    /// The family whose config applies; `None`: chosen from `env_id`.
    pub family: Option<Family>,
    /// Attention heads (`n_head`; the tensors do not show it). `None`: the family's (4).
    pub heads: Option<usize>,
    /// Accept sizes (width, layers, K, code dimension) other than the family's: for small test
    /// models and width experiments. The data sizes (T, L) are always checked.
    pub any_size: bool,
}

/// One official file: its name and digest, and its tensors by name.
pub struct StateDict {
    /// The file's name (errors name it).
    pub file: String,
    pub sha256: String,
    pub tensors: BTreeMap<String, Tensor>,
}

impl StateDict {
    /// Reads a state dict saved by `torch.save(model.state_dict(), path)` (the PyTorch zip
    /// format of torch ≥ 1.6; CUDA tensors are read onto the CPU).
    pub fn read(path: &Path) -> Result<Self, ModelError> {
        let file = file_name(path);
        if !path.exists() {
            return Err(ModelError::Io(format!("{}: no such file", path.display())));
        }
        let record = file_record(path)?;
        let bytes = std::fs::read(path)
            .map_err(|e| ModelError::Io(format!("{}: cannot read: {e}", path.display())))?;
        let loaded = crate::torch_file::read_state_dict(&bytes).map_err(|why| {
            ModelError::Checkpoint(format!(
                "{file}: not a PyTorch state dict as the official trainers save it \
                 (torch.save(model.state_dict(), path), zip format): {why}"
            ))
        })?;
        let mut tensors = BTreeMap::new();
        for (k, v) in loaded {
            if tensors.insert(k.clone(), v).is_some() {
                return Err(ModelError::Checkpoint(format!(
                    "{file}: tensor {k} appears twice"
                )));
            }
        }
        Ok(Self {
            file,
            sha256: record.sha256,
            tensors,
        })
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}

/// The tensors of one official file, taken out by name so that what is left at the end is
/// reported as unexpected.
struct Source {
    file: String,
    tensors: BTreeMap<String, Tensor>,
}

impl Source {
    fn bad(&self, m: String) -> ModelError {
        ModelError::Checkpoint(format!("{}: {m}", self.file))
    }

    fn peek(&self, name: &str) -> Result<&Tensor, ModelError> {
        self.tensors.get(name).ok_or_else(|| {
            self.bad(format!(
                "tensor {name} is missing (not a state dict of the official model?)"
            ))
        })
    }

    /// Dimension `dim` of tensor `name`, which must have `rank` dimensions.
    fn dim(&self, name: &str, rank: usize, dim: usize) -> Result<usize, ModelError> {
        let t = self.peek(name)?;
        let size = t.size();
        if size.len() != rank {
            return Err(self.bad(format!(
                "tensor {name} has shape {size:?}, expected {rank} dimensions"
            )));
        }
        Ok(size[dim] as usize)
    }

    /// Takes tensor `name`, which must have shape `shape` and be float32.
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor, ModelError> {
        let t = self.peek(name)?;
        let want: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        if t.size() != want {
            return Err(self.bad(format!(
                "tensor {name} has shape {:?}, expected {want:?}",
                t.size()
            )));
        }
        if t.kind() != Kind::Float {
            return Err(self.bad(format!("tensor {name} is {:?}, expected float32", t.kind())));
        }
        Ok(self.tensors.remove(name).expect("present"))
    }

    /// Number of blocks `prefix.{i}.` (consecutive from 0).
    fn count_blocks(&self, prefix: &str) -> usize {
        (0..)
            .take_while(|i| {
                self.tensors
                    .contains_key(&format!("{prefix}.{i}.ln1.weight"))
            })
            .count()
    }

    fn finish(&self) -> Result<(), ModelError> {
        match self.tensors.keys().next() {
            Some(extra) => Err(ModelError::Checkpoint(format!(
                "{}: unexpected tensor {extra} (not part of the official model this importer maps)",
                self.file
            ))),
            None => Ok(()),
        }
    }
}

/// Maps the official block `src.{i}` into lmap's `dst.{i}`; checks and drops the causal mask.
fn map_block(
    src: &mut Source,
    from: &str,
    to: &str,
    width: usize,
    tokens: usize,
    out: &mut BTreeMap<String, Tensor>,
) -> Result<(), ModelError> {
    let e = width;
    for ln in ["ln1", "ln2"] {
        for p in ["weight", "bias"] {
            out.insert(
                format!("{to}.{ln}.{p}"),
                src.take(&format!("{from}.{ln}.{p}"), &[e])?,
            );
        }
    }
    // Fused qkv: rows [query; key; value] (lmap's Block splits them in this order).
    let mut w = Vec::new();
    let mut b = Vec::new();
    for part in ["query", "key", "value"] {
        w.push(src.take(&format!("{from}.attn.{part}.weight"), &[e, e])?);
        b.push(src.take(&format!("{from}.attn.{part}.bias"), &[e])?);
    }
    out.insert(format!("{to}.qkv.weight"), Tensor::cat(&w, 0));
    out.insert(format!("{to}.qkv.bias"), Tensor::cat(&b, 0));
    for (official, lmap, shape) in [
        ("attn.proj.weight", "proj.weight", vec![e, e]),
        ("attn.proj.bias", "proj.bias", vec![e]),
        ("mlp.0.weight", "fc.weight", vec![4 * e, e]),
        ("mlp.0.bias", "fc.bias", vec![4 * e]),
        ("mlp.2.weight", "out.weight", vec![e, 4 * e]),
        ("mlp.2.bias", "out.bias", vec![e]),
    ] {
        out.insert(
            format!("{to}.{lmap}"),
            src.take(&format!("{from}.{official}"), &shape)?,
        );
    }
    let mask_name = format!("{from}.attn.mask");
    let n = src.dim(&mask_name, 4, 2)?;
    if n < tokens {
        return Err(src.bad(format!(
            "tensor {mask_name} covers {n} positions, fewer than the {tokens} tokens of a window"
        )));
    }
    let mask = src.take(&mask_name, &[1, 1, n, n])?;
    let head = mask.narrow(2, 0, tokens as i64).narrow(3, 0, tokens as i64);
    let causal = Tensor::ones(
        [1, 1, tokens as i64, tokens as i64],
        (Kind::Float, Device::Cpu),
    )
    .tril(0);
    if !head.ne(0.0).to_kind(Kind::Float).equal(&causal) {
        return Err(src.bad(format!(
            "tensor {mask_name} is not a causal (lower-triangular) mask; lmap's attention is causal"
        )));
    }
    Ok(())
}

/// Positions `[1, rows, E]` → lmap's `[T, E]` (the first T rows, the only ones the official
/// models read for windows of T tokens).
fn positions(
    src: &mut Source,
    name: &str,
    rows: usize,
    width: usize,
    tokens: usize,
) -> Result<Tensor, ModelError> {
    let t = src.take(name, &[1, rows, width])?;
    Ok(t.squeeze_dim(0).narrow(0, 0, tokens as i64).contiguous())
}

/// Sizes read from the two state dicts.
#[derive(Debug, Clone, PartialEq)]
pub struct OfficialSizes {
    pub shape: TokenShape,
    pub model: ModelConfig,
    pub position_rows: usize,
}

/// Reads the sizes from the tensors' shapes and checks them against each other and against the
/// family config (data sizes always; network sizes unless `any_size`).
fn sizes(
    vq: &Source,
    prior: &Source,
    cfg: &FamilyConfig,
    heads: usize,
    any_size: bool,
) -> Result<OfficialSizes, ModelError> {
    let width = vq.dim("model.embed.weight", 2, 0)?;
    let input_dim = vq.dim("model.embed.weight", 2, 1)?;
    let k = vq.dim("model.codebook.embedding", 2, 0)?;
    let code_dim = vq.dim("model.codebook.embedding", 2, 1)?;
    let obs_dim = prior.dim("state_emb.weight", 2, 1)?;
    let position_rows = vq.dim("model.pos_emb", 3, 1)?;
    let l = cfg.macro_len;
    // transition_dim = O + L·A + 2 (scripts/train.py, task_type "locomotion").
    let act_total = input_dim.saturating_sub(obs_dim + 2);
    if act_total == 0 || !act_total.is_multiple_of(l) {
        return Err(vq.bad(format!(
            "tensor model.embed.weight has {input_dim} input columns, which is not \
             O + L·A + 2 for O = {obs_dim} (the prior's state_emb) and L = {l}"
        )));
    }
    let act_dim = act_total / l;
    let tokens = cfg.tokens_per_window();
    if position_rows != cfg.subsampled_sequence_length {
        return Err(vq.bad(format!(
            "tensor model.pos_emb has {position_rows} rows, but the {:?} family's \
             subsampled_sequence_length is {} (windows of {tokens} tokens)",
            cfg.family, cfg.subsampled_sequence_length
        )));
    }
    let model = ModelConfig {
        width,
        heads,
        encoder_layers: vq.count_blocks("model.encoder"),
        decoder_layers: vq.count_blocks("model.decoder"),
        prior_layers: prior.count_blocks("blocks"),
        codebook_size: k,
        code_dim,
        dropout: cfg.model.dropout,
    };
    model
        .validate()
        .map_err(|e| ModelError::Checkpoint(format!("sizes read from the tensors: {e}")))?;
    if !any_size {
        let want = &cfg.model;
        for (field, got, expected) in [
            ("width (n_embd × n_head)", model.width, want.width),
            ("encoder layers", model.encoder_layers, want.encoder_layers),
            ("decoder layers", model.decoder_layers, want.decoder_layers),
            ("prior layers", model.prior_layers, want.prior_layers),
            ("codebook size K", model.codebook_size, want.codebook_size),
            ("code dimension", model.code_dim, want.code_dim),
        ] {
            if got != expected {
                return Err(ModelError::Checkpoint(format!(
                    "{field}: the tensors have {got}, the official {:?} config has {expected} \
                     (pass --any-size to import other sizes)",
                    cfg.family
                )));
            }
        }
    }
    let shape = TokenShape {
        obs_dim,
        act_dim,
        macro_len: l,
        tokens_per_window: tokens,
    };
    Ok(OfficialSizes {
        shape,
        model,
        position_rows,
    })
}

/// lmap VQ-VAE variables from the official `VQContinuousVAE` state dict (consumed).
fn vqvae_mapping(
    src: &mut Source,
    s: &OfficialSizes,
) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let (e, t, d) = (s.model.width, s.shape.tokens_per_window, s.model.code_dim);
    let (k, o) = (s.model.codebook_size, s.shape.obs_dim);
    let mut out = BTreeMap::new();
    let pos = positions(src, "model.pos_emb", s.position_rows, e, t)?;
    out.insert("encoder.pos_emb".into(), pos.copy());
    out.insert("decoder.pos_emb".into(), pos);
    let linears: [(&str, &str, usize, usize); 5] = [
        ("model.embed", "encoder.embed", s.shape.input_dim(), e),
        ("model.cast_embed", "encoder.cast", e, d),
        // latent_mixing's input is [s ; zq], as lmap's mix.
        ("model.latent_mixing", "decoder.mix", o + d, e),
        ("model.predict", "decoder.predict", e, s.shape.output_dim()),
        ("model.ln_f", "decoder.ln", 0, e),
    ];
    for (from, to, input, output) in linears {
        let wshape = if input == 0 {
            vec![output]
        } else {
            vec![output, input]
        };
        out.insert(
            format!("{to}.weight"),
            src.take(&format!("{from}.weight"), &wshape)?,
        );
        out.insert(
            format!("{to}.bias"),
            src.take(&format!("{from}.bias"), &[output])?,
        );
    }
    for i in 0..s.model.encoder_layers {
        map_block(
            src,
            &format!("model.encoder.{i}"),
            &format!("encoder.blocks.{i}"),
            e,
            t,
            &mut out,
        )?;
    }
    for i in 0..s.model.decoder_layers {
        map_block(
            src,
            &format!("model.decoder.{i}"),
            &format!("decoder.blocks.{i}"),
            e,
            t,
            &mut out,
        )?;
    }
    let embedding = src.take("model.codebook.embedding", &[k, d])?;
    let bad_rows = embedding
        .isfinite()
        .all_dim(1, false)
        .logical_not()
        .nonzero()
        .reshape([-1]);
    let bad_rows = Vec::<i64>::try_from(&bad_rows).unwrap_or_default();
    if !bad_rows.is_empty() {
        return Err(src.bad(format!(
            "tensor model.codebook.embedding: codes {bad_rows:?} are not finite (dead codes whose \
             EMA count underflowed in the official training; such a codebook cannot be served)"
        )));
    }
    out.insert("codebook.embedding".into(), embedding);
    out.insert(
        "codebook.ema_count".into(),
        src.take("model.codebook.ema_count", &[k])?,
    );
    out.insert(
        "codebook.ema_w".into(),
        src.take("model.codebook.ema_w", &[k, d])?,
    );
    Ok(out)
}

/// lmap prior variables from the official `TransformerPrior` state dict (consumed).
fn prior_mapping(
    src: &mut Source,
    s: &OfficialSizes,
) -> Result<BTreeMap<String, Tensor>, ModelError> {
    let (e, t, k, o) = (
        s.model.width,
        s.shape.tokens_per_window,
        s.model.codebook_size,
        s.shape.obs_dim,
    );
    let mut out = BTreeMap::new();
    let rows = src.dim("pos_emb", 3, 1)?;
    if rows < t {
        return Err(src.bad(format!(
            "tensor pos_emb has {rows} rows, fewer than the {t} tokens of a window"
        )));
    }
    out.insert("pos_emb".into(), positions(src, "pos_emb", rows, e, t)?);
    out.insert("tok_emb".into(), src.take("tok_emb.weight", &[k, e])?);
    out.insert(
        "state_emb.weight".into(),
        src.take("state_emb.weight", &[e, o])?,
    );
    out.insert("state_emb.bias".into(), src.take("state_emb.bias", &[e])?);
    for i in 0..s.model.prior_layers {
        map_block(
            src,
            &format!("blocks.{i}"),
            &format!("blocks.{i}"),
            e,
            t,
            &mut out,
        )?;
    }
    out.insert("ln.weight".into(), src.take("ln_f.weight", &[e])?);
    out.insert("ln.bias".into(), src.take("ln_f.bias", &[e])?);
    out.insert("head.weight".into(), src.take("head.weight", &[k, e])?);
    Ok(out)
}

/// z-scoring statistics as the official `SequenceDataset` computes them (reference §1.2, §1.4):
/// over the `qlearning_dataset` transitions (the file's last step dropped), numpy mean and std
/// (ddof 0, **no epsilon**); the value statistics over the discounted returns-to-go (the current
/// reward included, the terminal reward replaced by the penalty, no bootstrap). With
/// `normalize == false` (AntMaze) everything is the identity (mean 0, std 1).
pub fn official_normalizer(
    data: &RawDataset,
    cfg: &FamilyConfig,
    env: &EnvConfig,
) -> Result<Normalizer, ModelError> {
    data.validate()?;
    let (o, a) = (data.obs_dim, data.act_dim);
    if !cfg.normalize {
        return Ok(Normalizer {
            obs_mean: vec![0.0; o],
            obs_std: vec![1.0; o],
            act_mean: vec![0.0; a],
            act_std: vec![1.0; a],
            return_mean: 0.0,
            return_std: 1.0,
        });
    }
    let n = data.len().saturating_sub(1);
    if n == 0 {
        return Err(ModelError::Dataset(
            "rewards: the dataset has fewer than 2 steps".into(),
        ));
    }
    let kept = RawDataset {
        obs_dim: o,
        act_dim: a,
        observations: data.observations[..n * o].to_vec(),
        actions: data.actions[..n * a].to_vec(),
        rewards: data.rewards[..n].to_vec(),
        terminals: data.terminals[..n].to_vec(),
        timeouts: data.timeouts[..n].to_vec(),
    };
    let stats = |field: &str, values: &[f32], width: usize| -> Result<_, ModelError> {
        let mut mean = vec![0f64; width];
        for row in values.chunks_exact(width) {
            row.iter().zip(&mut mean).for_each(|(&x, m)| *m += x as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0f64; width];
        for row in values.chunks_exact(width) {
            for d in 0..width {
                let x = row[d] as f64 - mean[d];
                var[d] += x * x;
            }
        }
        let std: Vec<f32> = var.iter().map(|v| (v / n as f64).sqrt() as f32).collect();
        if let Some(d) = std.iter().position(|&s| s.is_nan() || s <= 0.0) {
            return Err(ModelError::Dataset(format!(
                "{field}: dimension {d} is constant over the dataset; the official code's \
                 normalisation divides by its zero std"
            )));
        }
        Ok((mean.iter().map(|&m| m as f32).collect::<Vec<f32>>(), std))
    };
    let (obs_mean, obs_std) = stats("observations", &kept.observations, o)?;
    let (act_mean, act_std) = stats("actions", &kept.actions, a)?;
    let rtg = returns_to_go(&kept, env);
    let (ret_mean, ret_std) = stats("rewards (their returns-to-go)", &rtg, 1)?;
    Ok(Normalizer {
        obs_mean,
        obs_std,
        act_mean,
        act_std,
        return_mean: ret_mean[0],
        return_std: ret_std[0],
    })
}

/// Where the normalisation statistics come from.
pub enum Statistics<'a> {
    /// The D4RL-format dataset the official models were trained on (computed as the official
    /// planner does, [`official_normalizer`]).
    Dataset { data: &'a RawDataset, name: String },
    /// Given explicitly (an lmap `normalization` object).
    Explicit { stats: Normalizer, name: String },
}

/// Imports the official VQ-VAE (`state_*.pt`) and prior (`prior_state_*.pt`) as an lmap
/// checkpoint (in memory; [`Checkpoint::save`] writes it).
pub fn import_official(
    vqvae: StateDict,
    prior: StateDict,
    statistics: Statistics<'_>,
    opts: &ImportOptions,
) -> Result<Checkpoint, ModelError> {
    let family = match opts.family {
        Some(f) => f,
        None => Family::for_env(&opts.env_id)?,
    };
    let cfg = FamilyConfig::of(family, &opts.env_id);
    let heads = opts.heads.unwrap_or(cfg.model.heads);
    let (vq_sha256, prior_sha256) = (vqvae.sha256, prior.sha256);
    let mut vq = Source {
        file: vqvae.file,
        tensors: vqvae.tensors,
    };
    let mut prior = Source {
        file: prior.file,
        tensors: prior.tensors,
    };
    let sizes = sizes(&vq, &prior, &cfg, heads, opts.any_size)?;
    // The prior's own sizes must agree with the VQ-VAE's.
    let prior_width = prior.dim("tok_emb.weight", 2, 1)?;
    let prior_k = prior.dim("tok_emb.weight", 2, 0)?;
    if prior_width != sizes.model.width || prior_k != sizes.model.codebook_size {
        return Err(prior.bad(format!(
            "tensor tok_emb.weight has shape [{prior_k}, {prior_width}], but the VQ-VAE has \
             K = {} codes and width {}: the files are not one model",
            sizes.model.codebook_size, sizes.model.width
        )));
    }
    let vq_tensors = vqvae_mapping(&mut vq, &sizes)?;
    vq.finish()?;
    let prior_tensors = prior_mapping(&mut prior, &sizes)?;
    prior.finish()?;

    let env = cfg.env(&opts.env_id);
    let (normalization, stats_name) = match statistics {
        Statistics::Dataset { data, name } => {
            if data.obs_dim != sizes.shape.obs_dim || data.act_dim != sizes.shape.act_dim {
                return Err(ModelError::Dataset(format!(
                    "{name}: observations of {} and actions of {}, but the official model has \
                     {} and {}",
                    data.obs_dim, data.act_dim, sizes.shape.obs_dim, sizes.shape.act_dim
                )));
            }
            (official_normalizer(data, &cfg, &env)?, name)
        }
        Statistics::Explicit { stats, name } => (stats, name),
    };
    normalization.validate(sizes.shape.obs_dim, sizes.shape.act_dim)?;

    let loss = VqLossConfig {
        alignment: Alignment::L1,
        ema_epsilon: 0.0,
        dead_code_threshold: 0.0,
        ..Default::default()
    };
    let mut manifest = Manifest::new(env, sizes.shape, sizes.model.clone(), loss, normalization);
    let record = |file: &str, digest: &str| TrainingRecord {
        dataset: stats_name.clone(),
        dataset_digest: digest.to_string(),
        steps: 0,
        seed: 0,
        batch_size: 512,
        learning_rate: 1e-4,
        final_losses: BTreeMap::from([(format!("imported from {file}"), 0.0)]),
        tokens_per_second: 0.0,
        wall_seconds: 0.0,
        cpu_seconds: 0.0,
    };
    manifest.vqvae = Some(record(&vq.file, &vq_sha256));
    manifest.prior = Some(record(&prior.file, &prior_sha256));
    manifest.notes = format!(
        "Imported from the official L-MAP code ({OFFICIAL_REPOSITORY}): {} and {}, {:?} config; \
         serve with compat = official.",
        vq.file, prior.file, family
    );
    manifest.import = Some(ImportRecord {
        source: OFFICIAL_REPOSITORY.into(),
        family,
        vqvae_file: vq.file.clone(),
        vqvae_sha256: vq_sha256,
        prior_file: prior.file.clone(),
        prior_sha256,
        position_rows: sizes.position_rows,
        normalization_source: stats_name,
    });
    // The search that reproduces the official planner is this checkpoint's default.
    manifest.planner.insert(
        "compat".into(),
        serde_json::Value::String("official".into()),
    );
    let mut ckpt = Checkpoint::untrained(manifest, Device::Cpu)?;
    copy_named(&mut ckpt.vqvae_vs, &vq_tensors, "", &vq.file, true)?;
    copy_named(&mut ckpt.prior_vs, &prior_tensors, "", &prior.file, true)?;
    Ok(ckpt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn families_follow_the_official_config() {
        let f = |id| Family::for_env(id).unwrap();
        assert_eq!(f("hopper-medium-replay-v2"), Family::Base);
        assert_eq!(f("halfcheetah-medium-expert-v2"), Family::Base);
        assert_eq!(f("pen-human-v0"), Family::Adroit);
        assert_eq!(f("door-cloned-v0"), Family::Adroit);
        // The config's typo (`human_expert_v0`) gives hammer-expert the base config.
        assert_eq!(f("hammer-expert-v0"), Family::Base);
        assert_eq!(f("antmaze-large-diverse-v0"), Family::AntMaze);
        assert!(Family::for_env("cartpole-v1").is_err());
        let ant = FamilyConfig::of(Family::AntMaze, "antmaze-umaze-v0");
        assert_eq!(
            (
                ant.tokens_per_window(),
                ant.model.codebook_size,
                ant.discount
            ),
            (5, 8192, 0.998)
        );
        assert!(!ant.normalize);
        let pen = FamilyConfig::of(Family::Adroit, "pen-human-v0");
        assert_eq!((pen.tokens_per_window(), pen.max_path_length), (5, 100));
        assert_eq!(
            FamilyConfig::of(Family::Base, "hopper").tokens_per_window(),
            2
        );
    }

    #[test]
    fn statistics_are_the_official_ones() {
        // 5 steps, one terminal at step 1; the last step (5.0 / 50.0) is dropped as in
        // qlearning_dataset_with_timeouts, and the stds have no epsilon.
        let data = RawDataset {
            obs_dim: 1,
            act_dim: 1,
            observations: vec![1.0, 2.0, 3.0, 4.0, 50.0],
            actions: vec![0.0, 2.0, 0.0, 2.0, 50.0],
            rewards: vec![1.0, 7.0, 1.0, 1.0, 100.0],
            terminals: vec![false, true, false, false, false],
            timeouts: vec![false; 5],
        };
        let cfg = FamilyConfig::of(Family::Base, "hopper");
        let env = EnvConfig {
            discount: 0.5,
            ..cfg.env("hopper")
        };
        let n = official_normalizer(&data, &cfg, &env).unwrap();
        assert_eq!(n.obs_mean, vec![2.5]);
        assert!((n.obs_std[0] - 1.25f32.sqrt()).abs() < 1e-7);
        assert_eq!((n.act_mean[0], n.act_std[0]), (1.0, 1.0));
        // Returns-to-go: [1 + 0.5·(-1000), -1000 (the penalty replaces 7), 1 + 0.5·1, 1].
        let rtg = [-499.0f64, -1000.0, 1.5, 1.0];
        let mean = rtg.iter().sum::<f64>() / 4.0;
        let std = (rtg.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
        assert!((n.return_mean as f64 - mean).abs() < 1e-3);
        assert!((n.return_std as f64 - std).abs() < 1e-3);
        // A constant dimension is refused (the official code would divide by zero).
        let flat = RawDataset {
            actions: vec![1.0; 5],
            ..data
        };
        let e = official_normalizer(&flat, &cfg, &env)
            .unwrap_err()
            .to_string();
        assert!(e.contains("actions") && e.contains("constant"), "{e}");
    }
}
