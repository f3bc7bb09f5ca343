//! The checkpoint loader and the dataset reader as entry points over arbitrary bytes, shared by
//! the cargo-fuzz targets `checkpoint_load` and `dataset_validate` (`fuzz/`) and the stable
//! corpus replay (`models/tests/fuzz_corpus.rs`); docs/fuzzing.md describes both.
//!
//! Each entry point writes what the input describes into a scratch directory, runs the loader
//! that `lmap-server` (checkpoints) or `lmap-train` (datasets) runs, and panics when a property
//! does not hold, so that libFuzzer and the tests both see it:
//! - nothing panics or aborts;
//! - a rejection is an error whose message names the file, field or key at fault;
//! - what is accepted is self-consistent (a checkpoint's tensors are finite float32 and as many
//!   as its files hold; a dataset's arrays have the lengths it claims and give finite tokens).
//!
//! [`checkpoint_load`]: the first byte selects what the rest is (`mode & 3`):
//! - 0: `manifest.json` alone ([`read_manifest`]), accepted ones written back and re-read equal;
//! - 1: one safetensors file ([`read_named_tensors`]), then loaded into the VQ-VAE of
//!   [`tiny_manifest`] ([`load_tensors`]: names, shapes, kinds, finiteness);
//! - 2, 3: a whole checkpoint directory ([`Checkpoint::load`]): `[u16 LE n][n bytes manifest]
//!   [u32 LE m][m bytes vqvae.safetensors][the rest: prior.safetensors]` (lengths are clamped to
//!   what is there; with `mode & 4` the prior file is absent).
//!
//! [`dataset_validate`]: the first byte selects raw HDF5 bytes (even) or a structured
//! description of the arrays (odd, [`encode_dataset`]) written with the hdf5 crate; then
//! [`RawDataset::read_hdf5`] and [`TokenDataset::new`], as `lmap-train` reads its data.

use std::path::{Path, PathBuf};

use tch::{Device, Kind};

use crate::checkpoint::{
    load_tensors, new_vqvae, read_manifest, read_named_tensors, write_manifest, Checkpoint,
    Manifest, TrainingRecord, MANIFEST_FILE, PRIOR_FILE, VQVAE_FILE,
};
use crate::config::{EnvConfig, ModelConfig, TokenShape};
use crate::dataset::{Normalizer, RawDataset, TokenDataset};
use crate::vqvae::VqLossConfig;
use crate::ModelError;

/// A scratch directory of this thread, emptied; removed again by [`Scratch`]'s drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(what: &str) -> Scratch {
        let id = format!("{:?}", std::thread::current().id());
        let id: String = id.chars().filter(|c| c.is_ascii_digit()).collect();
        let dir =
            std::env::temp_dir().join(format!("lmap-fuzz-{what}-{}-{id}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch directory");
        Scratch(dir)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

// ---------------------------------------------------------------------------------------------
// Checkpoints

/// The smallest valid checkpoint shape: width 2, one layer each, K = 4 codes of dimension 2,
/// observations of 2, actions of 1, macros of 2, windows of 2 tokens.
pub fn tiny_manifest() -> Manifest {
    let env = EnvConfig {
        env_id: "fuzz/Tiny-v0".into(),
        macro_len: 2,
        tokens_per_window: 2,
        discount: 0.99,
        termination_penalty: None,
        max_path_length: 8,
    };
    let shape = TokenShape {
        obs_dim: 2,
        act_dim: 1,
        macro_len: 2,
        tokens_per_window: 2,
    };
    let model = ModelConfig {
        width: 2,
        heads: 1,
        encoder_layers: 1,
        decoder_layers: 1,
        prior_layers: 1,
        codebook_size: 4,
        code_dim: 2,
        dropout: 0.0,
    };
    let normalization = Normalizer {
        obs_mean: vec![0.0; 2],
        obs_std: vec![1.0; 2],
        act_mean: vec![0.0],
        act_std: vec![1.0],
        return_mean: 0.0,
        return_std: 1.0,
    };
    let mut m = Manifest::new(env, shape, model, VqLossConfig::default(), normalization);
    let record = TrainingRecord {
        dataset: "fuzz".into(),
        dataset_digest: "sha256:0".into(),
        steps: 0,
        seed: 0,
        batch_size: 1,
        learning_rate: 1e-3,
        final_losses: Default::default(),
        tokens_per_second: 0.0,
        wall_seconds: 0.0,
        cpu_seconds: 0.0,
    };
    m.vqvae = Some(record.clone());
    m.prior = Some(record);
    m
}

/// A whole-checkpoint input of [`checkpoint_load`] (mode 2).
pub fn encode_checkpoint(manifest: &[u8], vqvae: &[u8], prior: &[u8]) -> Vec<u8> {
    let mut out = vec![2u8];
    out.extend((manifest.len() as u16).to_le_bytes());
    out.extend(manifest);
    out.extend((vqvae.len() as u32).to_le_bytes());
    out.extend(vqvae);
    out.extend(prior);
    out
}

/// Seeds of [`checkpoint_load`]: a valid tiny checkpoint (whole, with and without digests, and
/// each part alone) and a few near misses.
pub fn checkpoint_seeds() -> Result<Vec<(String, Vec<u8>)>, ModelError> {
    tch::manual_seed(0);
    let scratch = Scratch::new("seeds");
    let ckpt = Checkpoint::untrained(tiny_manifest(), Device::Cpu)?;
    ckpt.save(&scratch.0)?;
    let read =
        |f: &str| std::fs::read(scratch.0.join(f)).map_err(|e| ModelError::Io(e.to_string()));
    let with_digests = read(MANIFEST_FILE)?;
    let compact = |m: &Manifest| serde_json::to_vec(m).map_err(|e| ModelError::Io(e.to_string()));
    let plain = compact(&tiny_manifest())?;
    let (vqvae, prior) = (read(VQVAE_FILE)?, read(PRIOR_FILE)?);
    let mut seeds = vec![
        ("manifest".to_string(), [&[0u8][..], &plain].concat()),
        ("vqvae-tensors".to_string(), [&[1u8][..], &vqvae].concat()),
        (
            "whole".to_string(),
            encode_checkpoint(&plain, &vqvae, &prior),
        ),
        (
            "whole-digests".to_string(),
            encode_checkpoint(&with_digests, &vqvae, &prior),
        ),
        (
            "swapped-files".to_string(),
            encode_checkpoint(&plain, &prior, &vqvae),
        ),
    ];
    // Found by this target: model sizes far beyond the weights' (see Checkpoint::load).
    let mut huge = tiny_manifest();
    huge.model.width = 1 << 40;
    seeds.push((
        "huge-width".to_string(),
        encode_checkpoint(&compact(&huge)?, &vqvae, &prior),
    ));
    let mut no_prior = tiny_manifest();
    no_prior.prior = None;
    seeds.push((
        "manifest-no-prior".to_string(),
        [&[0u8][..], &compact(&no_prior)?].concat(),
    ));
    Ok(seeds)
}

fn message(e: &ModelError) -> &str {
    match e {
        ModelError::Config(m)
        | ModelError::Dataset(m)
        | ModelError::Checkpoint(m)
        | ModelError::Input(m)
        | ModelError::Io(m) => m,
        ModelError::Torch(_) => "",
    }
}

/// A loader's rejection: a checkpoint or i/o error whose message is not empty.
fn checkpoint_rejected(e: &ModelError) {
    assert!(
        matches!(e, ModelError::Checkpoint(_) | ModelError::Io(_)),
        "not a checkpoint error: {e:?}"
    );
    assert!(!message(e).trim().is_empty(), "an empty message: {e:?}");
}

/// Checks a VarStore as loaded: every tensor finite float32, and no more parameters than the
/// weight file's bytes hold.
fn loaded_consistently(vs: &tch::nn::VarStore, file: &Path) {
    let bytes = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    let mut parameters = 0u64;
    for (name, t) in vs.variables() {
        assert_eq!(t.kind(), Kind::Float, "{name}");
        assert!(
            t.isfinite().all().int64_value(&[]) == 1,
            "{name}: loaded with NaN or Inf"
        );
        parameters += t.numel() as u64;
    }
    assert!(
        parameters * 4 <= bytes,
        "{}: {parameters} parameters loaded from {bytes} bytes",
        file.display()
    );
}

/// Runs one [`checkpoint_load`] input; panics when a property of the module header fails.
pub fn checkpoint_load(data: &[u8]) {
    let Some((&mode, body)) = data.split_first() else {
        return;
    };
    let scratch = Scratch::new("ckpt");
    let dir = &scratch.0;
    match mode & 3 {
        0 => {
            std::fs::write(dir.join(MANIFEST_FILE), body).expect("scratch write");
            match read_manifest(dir) {
                Err(e) => checkpoint_rejected(&e),
                Ok(m) => {
                    m.validate().expect("an accepted manifest validates");
                    write_manifest(dir, &m).expect("an accepted manifest can be written");
                    let back = read_manifest(dir).expect("a written manifest reads back");
                    assert_eq!(back, m, "the manifest does not round-trip");
                }
            }
        }
        1 => {
            let path = dir.join(VQVAE_FILE);
            std::fs::write(&path, body).expect("scratch write");
            match read_named_tensors(&path, "weight file") {
                Err(e) => {
                    checkpoint_rejected(&e);
                    assert!(message(&e).starts_with(VQVAE_FILE), "{e}");
                }
                Ok(_) => {
                    let (mut vs, _model) = new_vqvae(&tiny_manifest(), Device::Cpu);
                    match load_tensors(&mut vs, &path) {
                        Err(e) => {
                            checkpoint_rejected(&e);
                            assert!(message(&e).starts_with(VQVAE_FILE), "{e}");
                        }
                        Ok(()) => loaded_consistently(&vs, &path),
                    }
                }
            }
        }
        _ => {
            let (manifest, rest) = take(body, 2);
            let (vqvae, prior) = take(rest, 4);
            std::fs::write(dir.join(MANIFEST_FILE), manifest).expect("scratch write");
            std::fs::write(dir.join(VQVAE_FILE), vqvae).expect("scratch write");
            if mode & 4 == 0 {
                std::fs::write(dir.join(PRIOR_FILE), prior).expect("scratch write");
            }
            match Checkpoint::load(dir, Device::Cpu) {
                Err(e) => checkpoint_rejected(&e),
                Ok(c) => {
                    c.manifest.validate().expect("a loaded manifest validates");
                    assert!(c.manifest.vqvae.is_some() && c.manifest.prior.is_some());
                    loaded_consistently(&c.vqvae_vs, &dir.join(VQVAE_FILE));
                    loaded_consistently(&c.prior_vs, &dir.join(PRIOR_FILE));
                    c.digest().expect("a loaded checkpoint has a digest");
                }
            }
        }
    }
}

/// Splits `[len (width bytes, LE)][len bytes][rest]`, the length clamped to what is there.
fn take(data: &[u8], width: usize) -> (&[u8], &[u8]) {
    let w = width.min(data.len());
    let mut len = [0u8; 8];
    len[..w].copy_from_slice(&data[..w]);
    let rest = &data[w..];
    let n = (u64::from_le_bytes(len) as usize).min(rest.len());
    rest.split_at(n)
}

// ---------------------------------------------------------------------------------------------
// Datasets

/// The keys [`dataset_validate`] describes, in input order (the last is not one of D4RL's).
pub const DATASET_KEYS: [&str; 7] = [
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
    "extra",
];

/// How one key of a structured dataset input is stored (`layout % 10` of its byte).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Not in the file.
    Absent = 0,
    /// float32 of the key's D4RL shape (`[N, O]`, `[N, A]`, `[N]`).
    F32 = 1,
    /// float64, D4RL shape.
    F64 = 2,
    /// int32, D4RL shape (values truncated).
    I32 = 3,
    /// bool (the HDF5 enum h5py writes), D4RL shape (value ≠ 0).
    Bool = 4,
    /// One rank less or more: `[N]` for a matrix, `[N, 1]` for a vector.
    OtherRank = 5,
    /// Rank 3: `[N, W, 1]`.
    Rank3 = 6,
    /// One step more than the others.
    Longer = 7,
    /// Fixed-length ASCII strings.
    Text = 8,
    /// A group, not a dataset.
    Group = 9,
}

impl Layout {
    fn of(b: u8) -> Layout {
        match b % 10 {
            0 => Layout::Absent,
            1 => Layout::F32,
            2 => Layout::F64,
            3 => Layout::I32,
            4 => Layout::Bool,
            5 => Layout::OtherRank,
            6 => Layout::Rank3,
            7 => Layout::Longer,
            8 => Layout::Text,
            _ => Layout::Group,
        }
    }
}

/// A structured input of [`dataset_validate`]: `n` steps, observation and action widths, the
/// time-out period given to the reader, the environment byte (macro length 1 + b % 3, window
/// 2 + (b >> 2) % 2 tokens, longest path 1 + (b >> 3) % 16, discount 1 with bit 64, a
/// termination penalty with bit 128), a layout per key of [`DATASET_KEYS`], then the values'
/// bytes (cycled; [`value`] maps each to a number, with NaN, ±Inf and ±f32::MAX among them).
pub fn encode_dataset(
    n: u8,
    obs: u8,
    act: u8,
    every: u8,
    env: u8,
    layouts: [Layout; 7],
    values: &[u8],
) -> Vec<u8> {
    let mut out = vec![1, n, obs, act, every, env];
    out.extend(layouts.iter().map(|&l| l as u8));
    out.extend(values);
    out
}

/// The number a value byte stands for.
pub fn value(b: u8) -> f32 {
    match b {
        0 => f32::NAN,
        1 => f32::INFINITY,
        2 => f32::NEG_INFINITY,
        3 => f32::MAX,
        4 => -f32::MAX,
        5 => f32::MIN_POSITIVE,
        _ => (b as f32 - 128.0) / 8.0,
    }
}

/// Seeds of [`dataset_validate`]: valid datasets (with and without time-outs and next
/// observations, rewards as `[N, 1]`) and near misses of each kind.
pub fn dataset_seeds() -> Vec<(String, Vec<u8>)> {
    use Layout::*;
    let vals: Vec<u8> = (0..64u16).map(|i| 130 + (i * 37 % 100) as u8).collect();
    let full = [F32, F32, F32, Bool, Bool, F32, Absent];
    let mut seeds = vec![
        (
            "valid".to_string(),
            encode_dataset(6, 2, 1, 4, 0x78, full, &vals),
        ),
        (
            "valid-no-timeouts".to_string(),
            encode_dataset(
                7,
                3,
                2,
                3,
                0x79,
                [F32, F32, F32, F32, Absent, Absent, F64],
                &vals,
            ),
        ),
        (
            "valid-f64-rank2-rewards".to_string(),
            encode_dataset(
                5,
                1,
                1,
                5,
                0x7a,
                [F64, F64, OtherRank, I32, Bool, F64, Group],
                &vals,
            ),
        ),
        (
            "nan-observation".to_string(),
            encode_dataset(4, 2, 1, 4, 8, full, &[140, 0, 150, 160]),
        ),
        (
            "huge-rewards".to_string(),
            encode_dataset(4, 1, 1, 4, 0x48, full, &[3, 3, 3, 3]),
        ),
        (
            "longer-actions".to_string(),
            encode_dataset(
                4,
                2,
                1,
                4,
                8,
                [F32, Longer, F32, Bool, Bool, F32, Absent],
                &vals,
            ),
        ),
        (
            "text-terminals".to_string(),
            encode_dataset(
                4,
                2,
                1,
                4,
                8,
                [F32, F32, F32, Text, Bool, F32, Absent],
                &vals,
            ),
        ),
        (
            "group-observations".to_string(),
            encode_dataset(
                4,
                2,
                1,
                4,
                8,
                [Group, F32, F32, Bool, Bool, Rank3, Absent],
                &vals,
            ),
        ),
    ];
    // A real file's bytes, for the raw mode (even first byte).
    if let Some(bytes) = write_structured(&seeds[0].1[1..]) {
        seeds.push(("raw-valid".to_string(), [&[0u8][..], &bytes].concat()));
    }
    seeds
}

/// The file a structured input describes, as bytes (for the raw seed).
fn write_structured(body: &[u8]) -> Option<Vec<u8>> {
    let scratch = Scratch::new("seed-h5");
    let path = scratch.0.join("data.h5");
    let _ = Structured::decode(body).write(&path);
    std::fs::read(&path).ok()
}

/// A decoded structured input.
struct Structured<'a> {
    n: usize,
    obs: usize,
    act: usize,
    every: usize,
    env: EnvConfig,
    layouts: [Layout; 7],
    values: &'a [u8],
}

impl<'a> Structured<'a> {
    fn decode(body: &'a [u8]) -> Structured<'a> {
        let b = |i: usize| body.get(i).copied().unwrap_or(0);
        let e = b(4);
        let mut layouts = [Layout::Absent; 7];
        for (k, l) in layouts.iter_mut().enumerate() {
            *l = Layout::of(b(5 + k));
        }
        Structured {
            n: b(0) as usize % 12,
            obs: b(1) as usize % 5,
            act: b(2) as usize % 4,
            every: b(3) as usize % 64,
            env: EnvConfig {
                env_id: "fuzz/Data-v0".into(),
                macro_len: 1 + (e as usize % 3),
                tokens_per_window: 2 + ((e as usize >> 2) % 2),
                discount: if e & 64 != 0 { 1.0 } else { 0.99 },
                termination_penalty: (e & 128 != 0).then_some(-100.0),
                max_path_length: 1 + ((e as usize >> 3) % 16),
            },
            layouts,
            values: body.get(12..).unwrap_or_default(),
        }
    }

    /// The `i`-th value byte (cycled; 128, i.e. 0.0, when there are none).
    fn byte(&self, i: usize) -> u8 {
        if self.values.is_empty() {
            128
        } else {
            self.values[i % self.values.len()]
        }
    }

    fn write(&self, path: &Path) -> hdf5::Result<()> {
        let file = hdf5::File::create(path)?;
        let mut at = 0usize;
        for (k, (&key, &layout)) in DATASET_KEYS.iter().zip(&self.layouts).enumerate() {
            let width = match k {
                0 | 5 => Some(self.obs),
                1 => Some(self.act),
                6 => Some(2),
                _ => None,
            };
            let n = if layout == Layout::Longer {
                self.n + 1
            } else {
                self.n
            };
            let shape: Vec<usize> = match (layout, width) {
                (Layout::OtherRank, Some(_)) => vec![n],
                (Layout::OtherRank, None) => vec![n, 1],
                (Layout::Rank3, w) => vec![n, w.unwrap_or(1), 1],
                (_, Some(w)) => vec![n, w],
                (_, None) => vec![n],
            };
            let count: usize = shape.iter().product();
            let nums: Vec<f32> = (0..count).map(|i| value(self.byte(at + i))).collect();
            at += count;
            let flags = || {
                nums.iter()
                    .map(|&v| v != 0.0 && !v.is_nan())
                    .collect::<Vec<bool>>()
            };
            match layout {
                Layout::Absent => {}
                Layout::Group => {
                    file.create_group(key)?;
                }
                Layout::F64 => {
                    let v: Vec<f64> = nums.iter().map(|&x| x as f64).collect();
                    file.new_dataset::<f64>()
                        .shape(shape)
                        .create(key)?
                        .write_raw(&v)?;
                }
                Layout::I32 => {
                    let v: Vec<i32> = nums.iter().map(|&x| x as i32).collect();
                    file.new_dataset::<i32>()
                        .shape(shape)
                        .create(key)?
                        .write_raw(&v)?;
                }
                Layout::Bool => {
                    file.new_dataset::<bool>()
                        .shape(shape)
                        .create(key)?
                        .write_raw(&flags())?;
                }
                Layout::Text => {
                    let v: Vec<hdf5::types::FixedAscii<8>> = nums
                        .iter()
                        .map(|x| {
                            let s = format!("{x}");
                            hdf5::types::FixedAscii::from_ascii(&s.as_bytes()[..s.len().min(8)])
                                .unwrap_or_default()
                        })
                        .collect();
                    file.new_dataset::<hdf5::types::FixedAscii<8>>()
                        .shape(shape)
                        .create(key)?
                        .write_raw(&v)?;
                }
                _ => {
                    file.new_dataset::<f32>()
                        .shape(shape)
                        .create(key)?
                        .write_raw(&nums)?;
                }
            }
        }
        Ok(())
    }
}

/// The keys a dataset error may name first, besides the file (`<path>: cannot open as HDF5`).
const ERROR_KEYS: [&str; 6] = [
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
];

fn dataset_rejected(e: &ModelError, path: &Path) {
    let m = message(e);
    let named = ERROR_KEYS.iter().any(|k| m.starts_with(&format!("{k}: ")))
        || m.starts_with(&format!("{}: cannot open as HDF5", path.display()));
    assert!(
        matches!(e, ModelError::Dataset(_)) && named,
        "a dataset error that names no key: {e:?}"
    );
}

/// Runs one [`dataset_validate`] input; panics when a property of the module header fails.
pub fn dataset_validate(data: &[u8]) {
    let Some((&mode, body)) = data.split_first() else {
        return;
    };
    let scratch = Scratch::new("data");
    let path = scratch.0.join("data.h5");
    let (every, env) = if mode & 1 == 0 {
        std::fs::write(&path, body).expect("scratch write");
        let mut env = Structured::decode(&[]).env;
        env.max_path_length = 1000;
        (env.max_path_length, env)
    } else {
        let d = Structured::decode(body);
        if let Err(e) = d.write(&path) {
            // Only what the hdf5 crate refuses to write (nothing of the layouts above).
            panic!("cannot write the structured dataset: {e}");
        }
        (d.every, d.env)
    };
    let raw = match RawDataset::read_hdf5(&path, every) {
        Err(e) => return dataset_rejected(&e, &path),
        Ok(raw) => raw,
    };
    raw.validate().expect("an accepted dataset validates");
    let n = raw.len();
    assert!(n > 0);
    assert_eq!(raw.observations.len(), n * raw.obs_dim);
    assert_eq!(raw.actions.len(), n * raw.act_dim);
    assert_eq!((raw.terminals.len(), raw.timeouts.len()), (n, n));
    match TokenDataset::new(&raw, &env) {
        Err(e) => dataset_rejected(&e, &path),
        Ok(tokens) => {
            assert_eq!(tokens.len(), n);
            let all: Vec<usize> = (0..tokens.len()).collect();
            let (t, terminal) = tokens.batch(&all);
            if let Some(i) = t.iter().position(|v| !v.is_finite()) {
                panic!(
                    "an accepted dataset gives a non-finite token value ({} at {i} of {:?})",
                    t[i], tokens.shape
                );
            }
            assert!(terminal.iter().all(|&v| v == 0.0 || v == 1.0));
        }
    }
}
