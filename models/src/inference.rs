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
//! - **bf16**: the matrix products' weights and inputs in bfloat16 (fast on CPUs with AMX-BF16 or
//!   AVX512-BF16, emulated and slow elsewhere; [`crate::precision`] decides); layer norms,
//!   attention, residuals, softmax and all values the search uses are float32.
//!
//! The passes themselves are [`crate::engine`]'s.

use std::cell::Cell;
use std::collections::HashMap;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tch::Kind;

pub use lmap_planner::DecodedBatch;

use crate::checkpoint::{Checkpoint, Manifest};
use crate::engine::{keep_freed_memory, Cache, FusedDecoder, FusedPrior};
use crate::ModelError;

/// Numeric precision of inference. What the server runs is configured as a
/// [`crate::precision::PrecisionSetting`] (`auto` by default).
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

/// Work actually done since the model was loaded (or [`Inference::reset_counters`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkCounters {
    /// Rows requested, over all calls.
    pub rows_requested: u64,
    /// Token positions run through the prior (not counting the padding rows of bucketed shapes).
    pub prior_tokens: u64,
    /// Token positions run through the decoder.
    pub decoder_tokens: u64,
}

/// A checkpoint's weights as the engine runs them, at one precision, with the manifest they
/// serve (shapes, codebook, normalization) and the options: immutable once built (every pass
/// reads them through `&self`), so that one copy behind an `Arc` serves every planner thread.
pub struct PackedModel {
    pub manifest: Manifest,
    pub options: InferenceOptions,
    prior: FusedPrior,
    decoder: FusedDecoder,
    /// The decoder ensemble's extra heads (`crate::ensemble`), empty without one.
    heads: Vec<FusedDecoder>,
}

impl PackedModel {
    /// The engine's copies of `checkpoint`'s weights at `options.precision`.
    pub fn new(checkpoint: &Checkpoint, options: InferenceOptions) -> Self {
        let kind = match options.precision {
            Precision::F32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        };
        Self {
            manifest: checkpoint.manifest.clone(),
            options,
            prior: FusedPrior::new(&checkpoint.prior, kind),
            decoder: FusedDecoder::new(&checkpoint.vqvae, kind),
            heads: checkpoint
                .heads
                .iter()
                .map(|h| FusedDecoder::new(&h.vqvae, kind))
                .collect(),
        }
    }
}

/// Batched inference over packed weights that may be shared, with this user's own work
/// counters: a `Cell`, so one user per thread, each with its own `Inference` over the same
/// `Arc<PackedModel>`.
pub struct Inference {
    packed: Arc<PackedModel>,
    counters: Cell<WorkCounters>,
}

/// A checkpoint ready to serve: its [`Inference`] (which it dereferences to) and the checkpoint
/// the weights were packed from, which a change of precision repacks and the tests hold the
/// engine to. A server keeps only the [`Inference`] ([`InferenceModel::into_inference`]): the
/// checkpoint's tensors would be a second copy of the weights.
pub struct InferenceModel {
    pub checkpoint: Checkpoint,
    inference: Inference,
}

/// Distinct rows by exact bit pattern: (index of each distinct row's first occurrence, the
/// distinct row of every input row).
fn distinct<K: std::hash::Hash + Eq>(keys: impl Iterator<Item = K>) -> (Vec<usize>, Vec<usize>) {
    let mut seen: HashMap<K, usize> = HashMap::new();
    let mut firsts = Vec::new();
    let inverse = keys
        .enumerate()
        .map(|(i, k)| {
            *seen.entry(k).or_insert_with(|| {
                firsts.push(i);
                firsts.len() - 1
            })
        })
        .collect();
    (firsts, inverse)
}

/// `rows` padded (with copies of its last row) to a bucketed length: the matrix library prepares
/// its bf16 kernels per shape, so passes keep to a few shapes: powers of two up to 16 rows, then
/// multiples of 16 (measured: without padding a budget-aware decision took 1.3–1.9× longer).
fn padded(mut rows: Vec<usize>) -> Vec<usize> {
    let n = rows.len();
    let target = if n <= 16 {
        n.next_power_of_two()
    } else {
        n.div_ceil(16) * 16
    };
    if let Some(&last) = rows.last() {
        rows.resize(target, last);
    }
    rows
}

/// Rows `index` of `src` [.., width], in order.
fn pick<T: Copy>(src: &[T], width: usize, index: &[usize]) -> Vec<T> {
    let mut out = Vec::with_capacity(index.len() * width);
    for &i in index {
        out.extend_from_slice(&src[i * width..(i + 1) * width]);
    }
    out
}

impl InferenceModel {
    /// Default options (f32, the reference). The server picks its precision with
    /// [`crate::precision::resolve`].
    pub fn new(checkpoint: Checkpoint) -> Self {
        Self::with_options(checkpoint, InferenceOptions::default())
    }

    pub fn with_options(mut checkpoint: Checkpoint, options: InferenceOptions) -> Self {
        keep_freed_memory();
        checkpoint.vqvae_vs.freeze();
        checkpoint.prior_vs.freeze();
        let packed = Arc::new(PackedModel::new(&checkpoint, options));
        Self {
            checkpoint,
            inference: Inference::new(packed),
        }
    }

    /// Repacks the weights at `precision` (nothing when it is the current one).
    pub fn set_precision(&mut self, precision: Precision) {
        let options = self.options();
        if precision != options.precision {
            let options = InferenceOptions {
                precision,
                ..options
            };
            self.inference.packed = Arc::new(PackedModel::new(&self.checkpoint, options));
        }
    }

    /// Packs the weights again, in the layout the process's sgemm kernel now prefers (the
    /// benchmark's side-by-side runs switch kernels; a server packs once).
    pub fn repack(&mut self) {
        self.inference.packed = Arc::new(PackedModel::new(&self.checkpoint, self.options()));
    }

    /// The inference alone, the checkpoint's tensors freed.
    pub fn into_inference(self) -> Inference {
        self.inference
    }
}

impl std::ops::Deref for InferenceModel {
    type Target = Inference;
    fn deref(&self) -> &Inference {
        &self.inference
    }
}

impl From<InferenceModel> for Inference {
    fn from(m: InferenceModel) -> Inference {
        m.into_inference()
    }
}

impl Inference {
    /// A user of `packed`, its counters at zero.
    pub fn new(packed: Arc<PackedModel>) -> Self {
        Self {
            packed,
            counters: Cell::new(WorkCounters::default()),
        }
    }

    /// The packed weights, to share with another thread's [`Inference::new`].
    pub fn packed(&self) -> &Arc<PackedModel> {
        &self.packed
    }
    pub fn manifest(&self) -> &Manifest {
        &self.packed.manifest
    }
    pub fn options(&self) -> InferenceOptions {
        self.packed.options
    }
    pub fn obs_dim(&self) -> usize {
        self.packed.manifest.shape.obs_dim
    }
    /// Decoders that predict each (s, z): the VQ-VAE's own and the ensemble's extra heads.
    pub fn decoder_heads(&self) -> usize {
        1 + self.packed.heads.len()
    }
    pub fn codebook_size(&self) -> usize {
        self.packed.manifest.model.codebook_size
    }
    pub fn counters(&self) -> WorkCounters {
        self.counters.get()
    }
    pub fn reset_counters(&self) {
        self.counters.set(WorkCounters::default());
    }
    /// Puts back counters read before work that should not count (the precision measurement).
    pub(crate) fn set_counters(&self, c: WorkCounters) {
        self.counters.set(c);
    }
    fn count(&self, rows: usize, prior: usize, decoder: usize) {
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

    /// The rows to compute (distinct ones when merging duplicates, padded to a bucketed length)
    /// and, when merging, every requested row's index among them.
    fn rows(&self, states: &[f32], codes: &[&[u32]]) -> (Vec<usize>, Option<Vec<usize>>, usize) {
        let n = states.len() / self.obs_dim();
        let (rows, inverse) = if self.packed.options.merge_duplicates {
            let (firsts, inverse) = distinct((0..n).map(|i| self.key(states, codes, i)));
            (firsts, Some(inverse))
        } else {
            ((0..n).collect(), None)
        };
        let real = rows.len();
        (padded(rows), inverse, real)
    }

    /// `f` over consecutive chunks of at most `chunk_rows` of `rows`, outputs concatenated.
    fn chunked<T>(&self, rows: &[usize], mut f: impl FnMut(&[usize]) -> Vec<T>) -> Vec<T> {
        let mut out = Vec::new();
        for chunk in rows.chunks(self.packed.options.chunk_rows.max(1)) {
            out.extend(f(chunk));
        }
        out
    }

    /// Outputs [computed rows, width] back to every requested row.
    fn expand(out: &[f32], width: usize, inverse: &Option<Vec<usize>>, n: usize) -> Vec<f32> {
        match inverse {
            Some(inv) => pick(out, width, inv),
            None => out[..n * width].to_vec(),
        }
    }

    /// Position-0 caches of the prior for the given state rows, chunk by chunk.
    fn prior_prefixes(&self, states: &[f32], rows: &[usize]) -> Cache {
        let o = self.obs_dim();
        let parts = rows
            .chunks(self.packed.options.chunk_rows.max(1))
            .map(|c| self.packed.prior.first(&pick(states, o, c), false).1)
            .collect();
        Cache::concat(parts).expect("at least one row")
    }

    /// p(z | s): states [n, obs_dim] → [n, K].
    pub fn code_probs(&self, states: &[f32]) -> Result<Vec<f32>, ModelError> {
        let n = self.check_states(states)?;
        let (rows, inverse, real) = self.rows(states, &[]);
        let o = self.obs_dim();
        let probs = self.chunked(&rows, |c| {
            self.packed.prior.first(&pick(states, o, c), true).0
        });
        self.count(n, real, 0);
        Ok(Self::expand(&probs, self.codebook_size(), &inverse, n))
    }

    /// p(z' | z, s): states [n, obs_dim], codes [n] → [n, K].
    pub fn outcome_probs(&self, states: &[f32], codes: &[u32]) -> Result<Vec<f32>, ModelError> {
        let n = self.check_states(states)?;
        self.check_codes("codes", codes, n)?;
        let (rows, inverse, real) = self.rows(states, &[codes]);
        let o = self.obs_dim();
        let (probs, tokens) = if self.packed.options.share_prefixes {
            // Position 0 once per distinct state, then one position per row.
            let (prefixes, of_row) = distinct(rows.iter().map(|&r| self.key(states, &[], r)));
            let n_prefixes = prefixes.len();
            let prefix_states = padded(prefixes.iter().map(|&p| rows[p]).collect());
            let cache = self.prior_prefixes(states, &prefix_states);
            let mut start = 0;
            let probs = self.chunked(&rows, |c| {
                let of = &of_row[start..start + c.len()];
                start += c.len();
                self.packed
                    .prior
                    .second(&pick(codes, 1, c), &pick(states, o, c), &cache, of)
            });
            (probs, n_prefixes + real)
        } else {
            let probs = self.chunked(&rows, |c| {
                let s = pick(states, o, c);
                let past = self.packed.prior.first(&s, false).1;
                let own: Vec<usize> = (0..c.len()).collect();
                self.packed
                    .prior
                    .second(&pick(codes, 1, c), &s, &past, &own)
            });
            (probs, 2 * real)
        };
        self.count(n, tokens, 0);
        Ok(Self::expand(&probs, self.codebook_size(), &inverse, n))
    }

    /// Decodes (s, z) or (s, z, z') rows, with the VQ-VAE's own decoder only (`r0_spread` empty).
    pub fn decode(
        &self,
        states: &[f32],
        codes: &[u32],
        outcomes: Option<&[u32]>,
    ) -> Result<DecodedBatch, ModelError> {
        self.decode_rows(states, codes, outcomes, false)
    }

    /// As [`InferenceModel::decode`], and `r0_spread`: the spread of R̂0 over the decoder
    /// ensemble (empty for a model without one). Costs one token-0 pass per extra head and
    /// distinct (s, z), so only the ensemble support measure asks for it.
    pub fn decode_with_spread(
        &self,
        states: &[f32],
        codes: &[u32],
        outcomes: Option<&[u32]>,
    ) -> Result<DecodedBatch, ModelError> {
        self.decode_rows(states, codes, outcomes, true)
    }

    fn decode_rows(
        &self,
        states: &[f32],
        codes: &[u32],
        outcomes: Option<&[u32]>,
        spread: bool,
    ) -> Result<DecodedBatch, ModelError> {
        let n = self.check_states(states)?;
        self.check_codes("codes", codes, n)?;
        if let Some(out) = outcomes {
            self.check_codes("outcomes", out, n)?;
        }
        let o = self.obs_dim();
        let od = self.packed.decoder.output_dim();
        let dec = &self.packed.decoder;
        let (token0, token1, tokens) = match outcomes {
            None => {
                let (rows, inverse, real) = self.rows(states, &[codes]);
                let t0 = self.chunked(&rows, |c| {
                    dec.first(&pick(states, o, c), &pick(codes, 1, c)).0
                });
                (Self::expand(&t0, od, &inverse, n), None, real)
            }
            Some(outs) => {
                let (rows, inverse, real) = self.rows(states, &[codes, outs]);
                if self.packed.options.share_prefixes {
                    // Token 0 once per distinct (s, z), token 1 per row from its prefix's cache.
                    let (prefixes, of_row) =
                        distinct(rows.iter().map(|&r| self.key(states, &[codes], r)));
                    let n_prefixes = prefixes.len();
                    let prefix_rows = padded(prefixes.iter().map(|&p| rows[p]).collect());
                    let mut firsts = Vec::new();
                    let mut caches = Vec::new();
                    for c in prefix_rows.chunks(self.packed.options.chunk_rows.max(1)) {
                        let (t, cache) = dec.first(&pick(states, o, c), &pick(codes, 1, c));
                        firsts.extend(t);
                        caches.push(cache);
                    }
                    let cache = Cache::concat(caches).expect("at least one row");
                    let mut start = 0;
                    let t1 = self.chunked(&rows, |c| {
                        let of = &of_row[start..start + c.len()];
                        start += c.len();
                        dec.second(&pick(states, o, c), &pick(outs, 1, c), &cache, of)
                    });
                    let t0 = pick(&firsts, od, &of_row);
                    (
                        Self::expand(&t0, od, &inverse, n),
                        Some(Self::expand(&t1, od, &inverse, n)),
                        n_prefixes + real,
                    )
                } else {
                    let mut t0 = Vec::new();
                    let t1 = self.chunked(&rows, |c| {
                        let s = pick(states, o, c);
                        let (first, past) = dec.first(&s, &pick(codes, 1, c));
                        t0.extend(first);
                        let own: Vec<usize> = (0..c.len()).collect();
                        dec.second(&s, &pick(outs, 1, c), &past, &own)
                    });
                    (
                        Self::expand(&t0, od, &inverse, n),
                        Some(Self::expand(&t1, od, &inverse, n)),
                        2 * real,
                    )
                }
            }
        };
        self.count(n, 0, tokens);
        let shape = self.packed.manifest.shape;
        let m = shape.macro_dim();
        let column = |rows: &[f32], at: usize, len: usize| -> Vec<f32> {
            rows.chunks_exact(od)
                .flat_map(|r| r[at..at + len].iter().copied())
                .collect()
        };
        let norm = &self.packed.manifest.normalization;
        let mut decoded = DecodedBatch {
            r0: column(&token0, 0, 1),
            s0: column(&token0, 1, o),
            macro0: norm.denormalize_actions(&column(&token0, 1 + o, m)),
            ..Default::default()
        };
        if spread && !self.packed.heads.is_empty() {
            // Token 0 of every head, once per distinct (s, z): the spread of R̂0 over the heads.
            let (rows, inverse, real) = self.rows(states, &[codes]);
            let per_head: Vec<Vec<f32>> = self
                .packed
                .heads
                .iter()
                .map(|h| {
                    let t0 = self.chunked(&rows, |c| {
                        h.first(&pick(states, o, c), &pick(codes, 1, c)).0
                    });
                    column(&Self::expand(&t0, od, &inverse, n), 0, 1)
                })
                .collect();
            self.count(0, 0, real * per_head.len());
            decoded.r0_spread = (0..n)
                .map(|i| {
                    let values =
                        || std::iter::once(decoded.r0[i]).chain(per_head.iter().map(|v| v[i]));
                    let k = (per_head.len() + 1) as f64;
                    let mean = values().map(f64::from).sum::<f64>() / k;
                    let var = values().map(|x| (f64::from(x) - mean).powi(2)).sum::<f64>() / k;
                    var.sqrt() as f32
                })
                .collect();
        }
        if let Some(token1) = token1 {
            decoded.r1 = column(&token1, 0, 1);
            decoded.s1 = column(&token1, 1, o);
            decoded.p_term = column(&token1, 1 + o + m, 1);
        }
        Ok(decoded)
    }
}
