//! The batched inference API of a loaded checkpoint: what the planner's executor calls.
//!
//! All calls run under `no_grad` on whole batches. States in and out are normalized; returns are
//! normalized returns-to-go; macros come out de-normalized to raw action units.

use tch::{Device, Kind, Tensor};

use crate::checkpoint::Checkpoint;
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

/// Rows per forward pass. Larger batches are split: past a few hundred rows the activations
/// leave the caches and the per-row cost rises (see the models benchmark).
pub const DEFAULT_CHUNK_ROWS: usize = 256;

/// A checkpoint ready to serve: weights frozen, one device.
pub struct InferenceModel {
    pub checkpoint: Checkpoint,
    device: Device,
    /// Rows per forward pass (see [`DEFAULT_CHUNK_ROWS`]).
    pub chunk_rows: usize,
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>, ModelError> {
    Ok(Vec::<f32>::try_from(
        t.to_kind(Kind::Float).contiguous().view([-1]),
    )?)
}

impl InferenceModel {
    pub fn new(mut checkpoint: Checkpoint) -> Self {
        checkpoint.vqvae_vs.freeze();
        checkpoint.prior_vs.freeze();
        let device = checkpoint.vqvae_vs.device();
        Self {
            checkpoint,
            device,
            chunk_rows: DEFAULT_CHUNK_ROWS,
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.checkpoint.manifest.shape.obs_dim
    }
    pub fn codebook_size(&self) -> usize {
        self.checkpoint.manifest.model.codebook_size
    }

    fn states(&self, states: &[f32]) -> Result<(Tensor, i64), ModelError> {
        let o = self.obs_dim();
        if states.is_empty() || !states.len().is_multiple_of(o) {
            return Err(ModelError::Input(format!(
                "states: length {} is not a positive multiple of obs_dim {o}",
                states.len()
            )));
        }
        let n = (states.len() / o) as i64;
        Ok((
            Tensor::from_slice(states)
                .view([n, o as i64])
                .to_device(self.device),
            n,
        ))
    }

    fn codes(&self, field: &str, codes: &[u32], n: i64) -> Result<Tensor, ModelError> {
        if codes.len() as i64 != n {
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
        let v: Vec<i64> = codes.iter().map(|&c| c as i64).collect();
        Ok(Tensor::from_slice(&v).view([n, 1]).to_device(self.device))
    }

    /// Runs `f` on row chunks of `[n, ..]` inputs and concatenates the outputs along rows.
    fn chunked(&self, n: i64, f: impl Fn(i64, i64) -> Tensor) -> Tensor {
        let step = self.chunk_rows.max(1) as i64;
        if n <= step {
            return tch::no_grad(|| f(0, n));
        }
        let parts: Vec<Tensor> = (0..n)
            .step_by(step as usize)
            .map(|s| tch::no_grad(|| f(s, step.min(n - s))))
            .collect();
        Tensor::cat(&parts, 0)
    }

    /// p(z | s): states [n, obs_dim] → [n, K].
    pub fn code_probs(&self, states: &[f32]) -> Result<Vec<f32>, ModelError> {
        let (s, n) = self.states(states)?;
        let prior = &self.checkpoint.prior;
        to_vec(&self.chunked(n, |a, len| {
            prior
                .logits(None, &s.narrow(0, a, len), false)
                .select(1, 0)
                .softmax(-1, Kind::Float)
        }))
    }

    /// p(z' | z, s): states [n, obs_dim], codes [n] → [n, K].
    pub fn outcome_probs(&self, states: &[f32], codes: &[u32]) -> Result<Vec<f32>, ModelError> {
        let (s, n) = self.states(states)?;
        let z = self.codes("codes", codes, n)?;
        let prior = &self.checkpoint.prior;
        to_vec(&self.chunked(n, |a, len| {
            prior
                .logits(Some(&z.narrow(0, a, len)), &s.narrow(0, a, len), false)
                .select(1, 1)
                .softmax(-1, Kind::Float)
        }))
    }

    /// Decodes (s, z) or (s, z, z') rows.
    pub fn decode(
        &self,
        states: &[f32],
        codes: &[u32],
        outcomes: Option<&[u32]>,
    ) -> Result<Decoded, ModelError> {
        let (s, n) = self.states(states)?;
        let mut z = self.codes("codes", codes, n)?;
        if let Some(out) = outcomes {
            z = Tensor::cat(&[z, self.codes("outcomes", out, n)?], 1);
        }
        let shape = self.checkpoint.manifest.shape;
        let (o, m) = (shape.obs_dim as i64, shape.macro_dim() as i64);
        let vqvae = &self.checkpoint.vqvae;
        let out = self.chunked(n, |a, len| {
            vqvae.decode_codes(&s.narrow(0, a, len), &z.narrow(0, a, len))
        });
        let norm = &self.checkpoint.manifest.normalization;
        let token0 = out.select(1, 0);
        let mut decoded = Decoded {
            r0: to_vec(&token0.select(-1, 0))?,
            s0: to_vec(&token0.narrow(-1, 1, o))?,
            macro0: norm.denormalize_actions(&to_vec(&token0.narrow(-1, 1 + o, m))?),
            ..Default::default()
        };
        if outcomes.is_some() {
            let token1 = out.select(1, 1);
            decoded.r1 = to_vec(&token1.select(-1, 0))?;
            decoded.s1 = to_vec(&token1.narrow(-1, 1, o))?;
            decoded.p_term = to_vec(&token1.select(-1, 1 + o + m))?;
        }
        Ok(decoded)
    }
}
