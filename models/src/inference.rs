//! The batched inference API of a loaded checkpoint: what the planner's executor calls.
//!
//! All calls run under `no_grad` on whole batches. States in and out are normalized; returns are
//! normalized returns-to-go; macros come out de-normalized to raw action units.
//!
//! Three ways of doing less work, each an option (ALGORITHM §5, issue "20× cheaper"):
//! - **shared prefixes**: the decoder and the prior are causal, so token 0 of a (s, z, z') row
//!   depends on (s, z) only and position 0 of a prior row on s only. Each distinct prefix is
//!   computed once and every row extends it from its cached keys and values;
//! - **duplicate merging**: identical rows (a peaked prior samples the same outcome repeatedly)
//!   are computed once and copied back;
//! - **bf16**: weights and activations in bfloat16 (AMX on this CPU); outputs, softmax and all
//!   values the search uses are float32.

use std::cell::Cell;
use std::collections::HashMap;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::checkpoint::Checkpoint;
use crate::transformer::KvCache;
use crate::ModelError;

/// Decoded (s, z, z') rows, row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Decoded {
    /// [n] return-to-go of token 0 (depends on s and z only).
    pub r0: Vec<f32>,
    /// [n, obs_dim] token-0 state reconstruction.
    pub s0: Vec<f32>,
    /// [n, macro_len·act_dim] the macro of code z, raw action units.
    pub macro0: Vec<f32>,
    /// [n] token-1 return (empty when decoded without outcomes).
    pub r1: Vec<f32>,
    /// [n, obs_dim] predicted state after the macro (empty without outcomes).
    pub s1: Vec<f32>,
    /// [n] predicted terminal probability of token 1 (empty without outcomes).
    pub p_term: Vec<f32>,
}

/// Numeric precision of inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// The reference.
    #[default]
    F32,
    /// bfloat16 weights and activations, float32 outputs.
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
    pub fn parse(s: &str) -> Result<Self, ModelError> {
        match s {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            other => Err(ModelError::Config(format!(
                "precision: {other:?}, expected f32 or bf16"
            ))),
        }
    }
}

/// How the model does its work; none of these change what it computes beyond float rounding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct InferenceOptions {
    pub precision: Precision,
    pub share_prefixes: bool,
    pub merge_duplicates: bool,
    /// Rows per forward pass: past a few hundred rows the activations leave the caches and the
    /// per-row cost rises (see the models benchmark).
    pub chunk_rows: usize,
}

impl Default for InferenceOptions {
    fn default() -> Self {
        Self {
            precision: Precision::F32,
            share_prefixes: true,
            merge_duplicates: true,
            chunk_rows: 256,
        }
    }
}

impl InferenceOptions {
    /// Everything off: the official code's work (every row, every token, fp32).
    pub fn full_work() -> Self {
        Self {
            precision: Precision::F32,
            share_prefixes: false,
            merge_duplicates: false,
            chunk_rows: 256,
        }
    }
}

/// Work actually done since the model was loaded (or [`InferenceModel::reset_counters`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkCounters {
    /// Rows requested, over all calls.
    pub rows_requested: u64,
    /// Token positions run through the prior.
    pub prior_tokens: u64,
    /// Token positions run through the decoder.
    pub decoder_tokens: u64,
}

/// A checkpoint ready to serve: weights frozen, one device.
pub struct InferenceModel {
    pub checkpoint: Checkpoint,
    pub options: InferenceOptions,
    device: Device,
    kind: Kind,
    counters: Cell<WorkCounters>,
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    Ok(Vec::<f32>::try_from(
        t.to_kind(Kind::Float).contiguous().view([-1]),
    )?)
}

/// Distinct rows by exact bit pattern: (index of each distinct row's first occurrence, the
/// distinct row of every input row).
fn distinct<K: std::hash::Hash + Eq>(keys: impl Iterator<Item = K>) -> (Vec<i64>, Vec<i64>) {
    let mut seen: HashMap<K, i64> = HashMap::new();
    let mut firsts = Vec::new();
    let inverse = keys
        .enumerate()
        .map(|(i, k)| {
            *seen.entry(k).or_insert_with(|| {
                firsts.push(i as i64);
                firsts.len() as i64 - 1
            })
        })
        .collect();
    (firsts, inverse)
}

impl InferenceModel {
    /// Default options, at the precision the checkpoint's manifest asks for.
    pub fn new(checkpoint: Checkpoint) -> Self {
        let precision = checkpoint.manifest.precision;
        Self::with_options(
            checkpoint,
            InferenceOptions {
                precision,
                ..Default::default()
            },
        )
    }

    pub fn with_options(mut checkpoint: Checkpoint, options: InferenceOptions) -> Self {
        checkpoint.vqvae_vs.freeze();
        checkpoint.prior_vs.freeze();
        let kind = match options.precision {
            Precision::F32 => Kind::Float,
            Precision::Bf16 => {
                checkpoint.vqvae_vs.bfloat16();
                checkpoint.prior_vs.bfloat16();
                Kind::BFloat16
            }
        };
        let device = checkpoint.vqvae_vs.device();
        Self {
            checkpoint,
            options,
            device,
            kind,
            counters: Cell::new(WorkCounters::default()),
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.checkpoint.manifest.shape.obs_dim
    }
    pub fn codebook_size(&self) -> usize {
        self.checkpoint.manifest.model.codebook_size
    }
    pub fn counters(&self) -> WorkCounters {
        self.counters.get()
    }
    pub fn reset_counters(&self) {
        self.counters.set(WorkCounters::default());
    }
    fn count(&self, rows: usize, prior: i64, decoder: i64) {
        let mut c = self.counters.get();
        c.rows_requested += rows as u64;
        c.prior_tokens += prior as u64;
        c.decoder_tokens += decoder as u64;
        self.counters.set(c);
    }

    fn check_states(&self, states: &[f32]) -> Result<usize, ModelError> {
        let o = self.obs_dim();
        if states.is_empty() || !states.len().is_multiple_of(o) {
            return Err(ModelError::Input(format!(
                "states: length {} is not a positive multiple of obs_dim {o}",
                states.len()
            )));
        }
        Ok(states.len() / o)
    }

    fn check_codes(&self, field: &str, codes: &[u32], n: usize) -> Result<(), ModelError> {
        if codes.len() != n {
            return Err(ModelError::Input(format!(
                "{field}: {} entries for {n} states",
                codes.len()
            )));
        }
        let k = self.codebook_size() as u32;
        if let Some(c) = codes.iter().find(|&&c| c >= k) {
            return Err(ModelError::Input(format!(
                "{field}: code {c} is outside the codebook of {k}"
            )));
        }
        Ok(())
    }

    /// Key of row `i`: the state's bit pattern followed by the row's codes.
    fn key(&self, states: &[f32], codes: &[&[u32]], i: usize) -> Vec<u32> {
        let o = self.obs_dim();
        let mut k: Vec<u32> = states[i * o..(i + 1) * o]
            .iter()
            .map(|x| x.to_bits())
            .collect();
        k.extend(codes.iter().map(|c| c[i]));
        k
    }

    /// Distinct rows (when merging duplicates): their first indices, and every row's distinct index.
    fn rows(&self, states: &[f32], codes: &[&[u32]]) -> (Vec<i64>, Option<Vec<i64>>) {
        let n = states.len() / self.obs_dim();
        if !self.options.merge_duplicates {
            return ((0..n as i64).collect(), None);
        }
        let (firsts, inverse) = distinct((0..n).map(|i| self.key(states, codes, i)));
        (firsts, Some(inverse))
    }

    fn state_tensor(&self, states: &[f32], rows: &[i64]) -> Tensor {
        let o = self.obs_dim();
        let picked: Vec<f32> = rows
            .iter()
            .flat_map(|&r| states[r as usize * o..(r as usize + 1) * o].iter().copied())
            .collect();
        Tensor::from_slice(&picked)
            .view([rows.len() as i64, o as i64])
            .to_device(self.device)
            .to_kind(self.kind)
    }

    fn code_tensor(&self, codes: &[u32], rows: &[i64]) -> Tensor {
        let v: Vec<i64> = rows.iter().map(|&r| codes[r as usize] as i64).collect();
        Tensor::from_slice(&v).to_device(self.device)
    }

    /// Runs `f` over row chunks [start, len) of `n` rows and concatenates along rows.
    fn chunked(&self, n: i64, f: impl Fn(i64, i64) -> Tensor) -> Tensor {
        let step = self.options.chunk_rows.max(1) as i64;
        if n <= step {
            return f(0, n);
        }
        let parts: Vec<Tensor> = (0..n)
            .step_by(step as usize)
            .map(|s| f(s, step.min(n - s)))
            .collect();
        Tensor::cat(&parts, 0)
    }

    /// Scatters distinct-row outputs [u, ..] back to every requested row.
    fn expand(&self, out: Tensor, inverse: &Option<Vec<i64>>) -> Tensor {
        match inverse {
            Some(inv) => out.index_select(0, &Tensor::from_slice(inv).to_device(self.device)),
            None => out,
        }
    }

    fn softmax(logits: &Tensor) -> Tensor {
        logits.to_kind(Kind::Float).softmax(-1, Kind::Float)
    }

    /// p(z | s): states [n, obs_dim] → [n, K].
    pub fn code_probs(&self, states: &[f32]) -> Result<Vec<f32>, ModelError> {
        let n = self.check_states(states)?;
        let (rows, inverse) = self.rows(states, &[]);
        let s = self.state_tensor(states, &rows);
        let prior = &self.checkpoint.prior;
        let probs = tch::no_grad(|| {
            self.chunked(rows.len() as i64, |a, len| {
                Self::softmax(&prior.first(&s.narrow(0, a, len)).0)
            })
        });
        self.count(n, rows.len() as i64, 0);
        to_vec(&self.expand(probs, &inverse))
    }

    /// p(z' | z, s): states [n, obs_dim], codes [n] → [n, K].
    pub fn outcome_probs(&self, states: &[f32], codes: &[u32]) -> Result<Vec<f32>, ModelError> {
        let n = self.check_states(states)?;
        self.check_codes("codes", codes, n)?;
        let (rows, inverse) = self.rows(states, &[codes]);
        let prior = &self.checkpoint.prior;
        let z = self.code_tensor(codes, &rows);
        let (probs, tokens) = tch::no_grad(|| {
            if self.options.share_prefixes {
                // Position 0 once per distinct state, then one position per row.
                let (prefix_rows, of_row) =
                    distinct(rows.iter().map(|&r| self.key(states, &[], r as usize)));
                let s_prefix = self.state_tensor(
                    states,
                    &prefix_rows
                        .iter()
                        .map(|&p| rows[p as usize])
                        .collect::<Vec<_>>(),
                );
                let caches: Vec<KvCache> = (0..prefix_rows.len() as i64)
                    .step_by(self.options.chunk_rows.max(1))
                    .map(|a| {
                        prior
                            .first(&s_prefix.narrow(
                                0,
                                a,
                                (self.options.chunk_rows as i64).min(prefix_rows.len() as i64 - a),
                            ))
                            .1
                    })
                    .collect();
                let cache = concat_caches(caches);
                let s = self.state_tensor(states, &rows);
                let of_row = Tensor::from_slice(&of_row).to_device(self.device);
                let p = self.chunked(rows.len() as i64, |a, len| {
                    let c = cache.gather(&of_row.narrow(0, a, len));
                    Self::softmax(&prior.second(&z.narrow(0, a, len), &s.narrow(0, a, len), &c))
                });
                (p, prefix_rows.len() as i64 + rows.len() as i64)
            } else {
                let s = self.state_tensor(states, &rows);
                let z = z.view([-1, 1]);
                let p = self.chunked(rows.len() as i64, |a, len| {
                    Self::softmax(
                        &prior
                            .logits(Some(&z.narrow(0, a, len)), &s.narrow(0, a, len), false)
                            .select(1, 1),
                    )
                });
                (p, 2 * rows.len() as i64)
            }
        });
        self.count(n, tokens, 0);
        to_vec(&self.expand(probs, &inverse))
    }

    /// Decodes (s, z) or (s, z, z') rows.
    pub fn decode(
        &self,
        states: &[f32],
        codes: &[u32],
        outcomes: Option<&[u32]>,
    ) -> Result<Decoded, ModelError> {
        let n = self.check_states(states)?;
        self.check_codes("codes", codes, n)?;
        if let Some(out) = outcomes {
            self.check_codes("outcomes", out, n)?;
        }
        let shape = self.checkpoint.manifest.shape;
        let (o, m) = (shape.obs_dim as i64, shape.macro_dim() as i64);
        let vqvae = &self.checkpoint.vqvae;
        let chunk = self.options.chunk_rows.max(1) as i64;
        let (token0, token1, tokens) = tch::no_grad(|| match outcomes {
            None => {
                let (rows, inverse) = self.rows(states, &[codes]);
                let s = self.state_tensor(states, &rows);
                let z = self.code_tensor(codes, &rows);
                let t0 = self.chunked(rows.len() as i64, |a, len| {
                    vqvae
                        .decode_first(&s.narrow(0, a, len), &z.narrow(0, a, len))
                        .0
                });
                (self.expand(t0, &inverse), None, rows.len() as i64)
            }
            Some(outs) => {
                let (rows, inverse) = self.rows(states, &[codes, outs]);
                let s = self.state_tensor(states, &rows);
                let z = self.code_tensor(codes, &rows);
                let z1 = self.code_tensor(outs, &rows);
                if self.options.share_prefixes {
                    // Token 0 once per distinct (s, z), token 1 per row from its prefix's cache.
                    let (prefix_rows, of_row) =
                        distinct(rows.iter().map(|&r| self.key(states, &[codes], r as usize)));
                    let orig: Vec<i64> = prefix_rows.iter().map(|&p| rows[p as usize]).collect();
                    let sp = self.state_tensor(states, &orig);
                    let zp = self.code_tensor(codes, &orig);
                    let np = orig.len() as i64;
                    let mut firsts = Vec::new();
                    let mut caches = Vec::new();
                    for a in (0..np).step_by(chunk as usize) {
                        let len = chunk.min(np - a);
                        let (t, c) =
                            vqvae.decode_first(&sp.narrow(0, a, len), &zp.narrow(0, a, len));
                        firsts.push(t);
                        caches.push(c);
                    }
                    let t0p = Tensor::cat(&firsts, 0);
                    let cache = concat_caches(caches);
                    let of_row = Tensor::from_slice(&of_row).to_device(self.device);
                    let t1 = self.chunked(rows.len() as i64, |a, len| {
                        let c = cache.gather(&of_row.narrow(0, a, len));
                        vqvae.decode_second(&s.narrow(0, a, len), &z1.narrow(0, a, len), &c)
                    });
                    let t0 = t0p.index_select(0, &of_row);
                    (
                        self.expand(t0, &inverse),
                        Some(self.expand(t1, &inverse)),
                        np + rows.len() as i64,
                    )
                } else {
                    let zz = Tensor::stack(&[z, z1], 1);
                    let out = self.chunked(rows.len() as i64, |a, len| {
                        vqvae.decode_codes(&s.narrow(0, a, len), &zz.narrow(0, a, len))
                    });
                    let t0 = self.expand(out.select(1, 0), &inverse);
                    let t1 = self.expand(out.select(1, 1), &inverse);
                    (t0, Some(t1), 2 * rows.len() as i64)
                }
            }
        });
        self.count(n, 0, tokens);
        let norm = &self.checkpoint.manifest.normalization;
        let mut decoded = Decoded {
            r0: to_vec(&token0.select(-1, 0))?,
            s0: to_vec(&token0.narrow(-1, 1, o))?,
            macro0: norm.denormalize_actions(&to_vec(&token0.narrow(-1, 1 + o, m))?),
            ..Default::default()
        };
        if let Some(token1) = token1 {
            decoded.r1 = to_vec(&token1.select(-1, 0))?;
            decoded.s1 = to_vec(&token1.narrow(-1, 1, o))?;
            decoded.p_term = to_vec(&token1.select(-1, 1 + o + m))?;
        }
        Ok(decoded)
    }
}

fn concat_caches(mut parts: Vec<KvCache>) -> KvCache {
    if parts.len() == 1 {
        if let Some(only) = parts.pop() {
            return only;
        }
    }
    let layers = parts.first().map_or(0, |p| p.layers.len());
    KvCache {
        layers: (0..layers)
            .map(|l| {
                let ks: Vec<&Tensor> = parts.iter().map(|p| &p.layers[l].0).collect();
                let vs: Vec<&Tensor> = parts.iter().map(|p| &p.layers[l].1).collect();
                (Tensor::cat(&ks, 0), Tensor::cat(&vs, 0))
            })
            .collect(),
    }
}
