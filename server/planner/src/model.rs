//! The model interface of the planner: what a search asks of the VQ-VAE and the prior, and what it
//! gets back. All states are **normalized** (z-scored) observations, all returns are normalized
//! returns-to-go; macros come back de-normalized to raw action units.
//!
//! Requests are batches of independent rows, so an executor may concatenate the requests of many
//! searches ([`ModelRequest::concat`]), run one forward pass, and hand each search its rows back
//! ([`ModelResponse::split`]). Row `i` of a response must depend only on row `i` of the request.

use serde::{Deserialize, Serialize};
use std::ops::Range;

use super::error::PlannerError;

/// Sizes of the model a search runs against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelSpec {
    /// O: size of an observation (and of every predicted state).
    pub obs_dim: usize,
    /// A: size of one primitive action.
    pub act_dim: usize,
    /// L: primitive actions per macro action.
    pub macro_len: usize,
    /// K: number of codes in the codebook (width of every probability row).
    pub codebook_size: usize,
}

impl ModelSpec {
    /// Width of a macro: L·A.
    pub fn macro_width(&self) -> usize {
        self.macro_len * self.act_dim
    }

    /// Rejects zero sizes (the planner divides by and indexes with all of them).
    pub fn validate(&self) -> Result<(), PlannerError> {
        let fields = [
            ("spec.obs_dim", self.obs_dim),
            ("spec.act_dim", self.act_dim),
            ("spec.macro_len", self.macro_len),
            ("spec.codebook_size", self.codebook_size),
        ];
        for (field, v) in fields {
            if v == 0 {
                return Err(PlannerError::Input {
                    field,
                    reason: "must be at least 1".into(),
                });
            }
        }
        if self.codebook_size > u32::MAX as usize {
            return Err(PlannerError::Input {
                field: "spec.codebook_size",
                reason: "must fit in u32".into(),
            });
        }
        Ok(())
    }
}

/// One batched model call. Rows are independent.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelRequest {
    /// p(z | s) for each state.
    CodeProbs {
        /// [n, obs_dim] row-major normalized states.
        states: Vec<f32>,
    },
    /// p(z' | z, s) for each (state, code) row.
    OutcomeProbs {
        /// [n, obs_dim] row-major normalized states.
        states: Vec<f32>,
        /// [n] action codes.
        codes: Vec<u32>,
    },
    /// Decode (s, z, z') rows with the VQ-VAE decoder.
    Decode {
        /// [n, obs_dim] row-major normalized conditioning states.
        states: Vec<f32>,
        /// [n] action codes (token 0).
        codes: Vec<u32>,
        /// Some([n]) outcome codes for two tokens, or None to decode token 0 only (the final
        /// decision decode, the no-search ablation).
        outcomes: Option<Vec<u32>>,
        /// Whether the answer should carry `r0_spread` (the ensemble support measure): a model
        /// with a decoder ensemble runs its extra heads only when asked.
        with_spread: bool,
    },
}

/// The kind of a request: requests of one kind can be merged into one forward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum RequestKind {
    /// [`ModelRequest::CodeProbs`] (prior, sequence length 1).
    CodeProbs,
    /// [`ModelRequest::OutcomeProbs`] (prior, sequence length 2).
    OutcomeProbs,
    /// [`ModelRequest::Decode`] with `outcomes: None` (decoder, one token).
    DecodeOne,
    /// [`ModelRequest::Decode`] with `outcomes: Some` (decoder, two tokens).
    DecodeTwo,
}

impl ModelRequest {
    /// Which forward pass this request needs.
    pub fn kind(&self) -> RequestKind {
        match self {
            ModelRequest::CodeProbs { .. } => RequestKind::CodeProbs,
            ModelRequest::OutcomeProbs { .. } => RequestKind::OutcomeProbs,
            ModelRequest::Decode { outcomes: None, .. } => RequestKind::DecodeOne,
            ModelRequest::Decode {
                outcomes: Some(_), ..
            } => RequestKind::DecodeTwo,
        }
    }

    /// The normalized states, [n, obs_dim].
    pub fn states(&self) -> &[f32] {
        match self {
            ModelRequest::CodeProbs { states }
            | ModelRequest::OutcomeProbs { states, .. }
            | ModelRequest::Decode { states, .. } => states,
        }
    }

    /// Number of rows n.
    pub fn rows(&self, obs_dim: usize) -> usize {
        self.states().len() / obs_dim.max(1)
    }

    /// Checks that every field has n rows of the right width.
    pub fn validate(&self, spec: &ModelSpec) -> Result<usize, PlannerError> {
        let states = self.states();
        if (states.len() / spec.obs_dim) * spec.obs_dim != states.len() {
            return Err(PlannerError::Response(format!(
                "request.states has {} values, not a multiple of obs_dim {}",
                states.len(),
                spec.obs_dim
            )));
        }
        let n = states.len() / spec.obs_dim;
        let check = |field: &str, len: usize| {
            if len == n {
                Ok(())
            } else {
                Err(PlannerError::Response(format!(
                    "request.{field} has {len} rows, states has {n}"
                )))
            }
        };
        match self {
            ModelRequest::CodeProbs { .. } => {}
            ModelRequest::OutcomeProbs { codes, .. } => check("codes", codes.len())?,
            ModelRequest::Decode {
                codes, outcomes, ..
            } => {
                check("codes", codes.len())?;
                if let Some(o) = outcomes {
                    check("outcomes", o.len())?;
                }
            }
        }
        Ok(n)
    }

    /// Rows `range` of this request (for an executor that caps its batch size).
    pub fn slice(&self, obs_dim: usize, range: Range<usize>) -> ModelRequest {
        let s = &self.states()[range.start * obs_dim..range.end * obs_dim];
        match self {
            ModelRequest::CodeProbs { .. } => ModelRequest::CodeProbs { states: s.to_vec() },
            ModelRequest::OutcomeProbs { codes, .. } => ModelRequest::OutcomeProbs {
                states: s.to_vec(),
                codes: codes[range].to_vec(),
            },
            ModelRequest::Decode {
                codes,
                outcomes,
                with_spread,
                ..
            } => ModelRequest::Decode {
                states: s.to_vec(),
                codes: codes[range.clone()].to_vec(),
                outcomes: outcomes.as_ref().map(|o| o[range].to_vec()),
                with_spread: *with_spread,
            },
        }
    }

    /// Concatenates requests of one kind, in order, into one request (rows of `parts[0]` first).
    /// A decode asks for the spread of every row when any part asks for it.
    pub fn concat(parts: &[ModelRequest]) -> Result<ModelRequest, PlannerError> {
        let first = parts
            .first()
            .ok_or_else(|| PlannerError::Response("concat of zero requests".into()))?;
        let kind = first.kind();
        if let Some(p) = parts.iter().find(|p| p.kind() != kind) {
            return Err(PlannerError::Response(format!(
                "concat mixes request kinds {kind:?} and {:?}",
                p.kind()
            )));
        }
        let mut states = Vec::new();
        let mut codes = Vec::new();
        let mut outcomes = Vec::new();
        let mut spread = false;
        for p in parts {
            states.extend_from_slice(p.states());
            match p {
                ModelRequest::CodeProbs { .. } => {}
                ModelRequest::OutcomeProbs { codes: c, .. } => codes.extend_from_slice(c),
                ModelRequest::Decode {
                    codes: c,
                    outcomes: o,
                    with_spread,
                    ..
                } => {
                    spread |= *with_spread;
                    codes.extend_from_slice(c);
                    if let Some(o) = o {
                        outcomes.extend_from_slice(o);
                    }
                }
            }
        }
        Ok(match kind {
            RequestKind::CodeProbs => ModelRequest::CodeProbs { states },
            RequestKind::OutcomeProbs => ModelRequest::OutcomeProbs { states, codes },
            RequestKind::DecodeOne => ModelRequest::Decode {
                states,
                codes,
                outcomes: None,
                with_spread: spread,
            },
            RequestKind::DecodeTwo => ModelRequest::Decode {
                states,
                codes,
                outcomes: Some(outcomes),
                with_spread: spread,
            },
        })
    }
}

/// The answer to one [`ModelRequest`], row for row.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelResponse {
    /// [n, codebook_size] row-major probabilities (each row sums to 1), for `CodeProbs` and
    /// `OutcomeProbs`.
    Probs(Vec<f32>),
    /// For `Decode`.
    Decoded(DecodedBatch),
}

/// Decoder outputs for n (s, z, z') rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DecodedBatch {
    /// [n] normalized return-to-go of token 0 (depends on s, z only).
    pub r0: Vec<f32>,
    /// [n, obs_dim] token-0 state reconstruction (≈ s).
    pub s0: Vec<f32>,
    /// [n, macro_len * act_dim] the macro of code z, raw action units.
    pub macro0: Vec<f32>,
    /// [n] token-1 normalized return (empty when outcomes is None).
    pub r1: Vec<f32>,
    /// [n, obs_dim] predicted next state after the macro (empty when outcomes is None).
    pub s1: Vec<f32>,
    /// [n] predicted terminal probability of token 1 (empty when outcomes is None).
    pub p_term: Vec<f32>,
    /// [n] spread (standard deviation) of R̂0(s, z) over the model's decoder ensemble: how much
    /// the heads disagree on the return of (s, z). Empty for a model without an ensemble and
    /// for a request without `with_spread`.
    pub r0_spread: Vec<f32>,
}

impl DecodedBatch {
    /// Number of rows n.
    pub fn rows(&self) -> usize {
        self.r0.len()
    }

    /// Checks every field's length for n rows; `two_tokens` says whether token 1 is present.
    pub fn validate(
        &self,
        spec: &ModelSpec,
        n: usize,
        two_tokens: bool,
    ) -> Result<(), PlannerError> {
        let t1 = if two_tokens { n } else { 0 };
        let fields: [(&str, usize, usize); 6] = [
            ("r0", self.r0.len(), n),
            ("s0", self.s0.len(), n * spec.obs_dim),
            ("macro0", self.macro0.len(), n * spec.macro_width()),
            ("r1", self.r1.len(), t1),
            ("s1", self.s1.len(), t1 * spec.obs_dim),
            ("p_term", self.p_term.len(), t1),
        ];
        for (field, got, want) in fields {
            if got != want {
                return Err(PlannerError::Response(format!(
                    "decoded.{field} has {got} values, expected {want} for {n} rows"
                )));
            }
        }
        let finite = |field: &str, v: &[f32]| {
            if v.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(PlannerError::Response(format!(
                    "decoded.{field} contains a non-finite value"
                )))
            }
        };
        finite("r0", &self.r0)?;
        finite("s0", &self.s0)?;
        finite("macro0", &self.macro0)?;
        finite("r1", &self.r1)?;
        finite("s1", &self.s1)?;
        finite("p_term", &self.p_term)?;
        if !self.r0_spread.is_empty() && self.r0_spread.len() != n {
            return Err(PlannerError::Response(format!(
                "decoded.r0_spread has {} values, expected {n} for {n} rows (or none)",
                self.r0_spread.len()
            )));
        }
        if !self.r0_spread.iter().all(|x| x.is_finite() && *x >= 0.0) {
            return Err(PlannerError::Response(
                "decoded.r0_spread contains a negative or non-finite value".into(),
            ));
        }
        Ok(())
    }

    fn slice(&self, spec: &ModelSpec, range: Range<usize>) -> DecodedBatch {
        let o = spec.obs_dim;
        let m = spec.macro_width();
        let sl = |v: &[f32], w: usize| {
            if v.is_empty() {
                Vec::new()
            } else {
                v[range.start * w..range.end * w].to_vec()
            }
        };
        DecodedBatch {
            r0: sl(&self.r0, 1),
            s0: sl(&self.s0, o),
            macro0: sl(&self.macro0, m),
            r1: sl(&self.r1, 1),
            s1: sl(&self.s1, o),
            p_term: sl(&self.p_term, 1),
            r0_spread: sl(&self.r0_spread, 1),
        }
    }

    fn extend(&mut self, other: &DecodedBatch) {
        self.r0.extend_from_slice(&other.r0);
        self.s0.extend_from_slice(&other.s0);
        self.macro0.extend_from_slice(&other.macro0);
        self.r1.extend_from_slice(&other.r1);
        self.s1.extend_from_slice(&other.s1);
        self.p_term.extend_from_slice(&other.p_term);
        self.r0_spread.extend_from_slice(&other.r0_spread);
    }
}

impl ModelResponse {
    /// Concatenates responses of one kind, in order (the inverse of [`ModelResponse::split`]).
    pub fn concat(parts: Vec<ModelResponse>) -> Result<ModelResponse, PlannerError> {
        let mut it = parts.into_iter();
        let mut acc = it
            .next()
            .ok_or_else(|| PlannerError::Response("concat of zero responses".into()))?;
        for p in it {
            match (&mut acc, p) {
                (ModelResponse::Probs(a), ModelResponse::Probs(b)) => a.extend_from_slice(&b),
                (ModelResponse::Decoded(a), ModelResponse::Decoded(b)) => a.extend(&b),
                _ => {
                    return Err(PlannerError::Response(
                        "concat mixes Probs and Decoded responses".into(),
                    ))
                }
            }
        }
        Ok(acc)
    }

    /// Splits a response into consecutive parts of `rows[i]` rows each (the executor hands each
    /// search the rows of its own request). The row counts must add up to the response's rows.
    pub fn split(
        self,
        spec: &ModelSpec,
        rows: &[usize],
    ) -> Result<Vec<ModelResponse>, PlannerError> {
        let total: usize = rows.iter().sum();
        let mut out = Vec::with_capacity(rows.len());
        match self {
            ModelResponse::Probs(p) => {
                let k = spec.codebook_size;
                if p.len() != total * k {
                    return Err(PlannerError::Response(format!(
                        "probs has {} values, expected {} for {total} rows",
                        p.len(),
                        total * k
                    )));
                }
                let mut start = 0;
                for &r in rows {
                    out.push(ModelResponse::Probs(p[start * k..(start + r) * k].to_vec()));
                    start += r;
                }
            }
            ModelResponse::Decoded(d) => {
                if d.rows() != total {
                    return Err(PlannerError::Response(format!(
                        "decoded has {} rows, expected {total}",
                        d.rows()
                    )));
                }
                let mut start = 0;
                for &r in rows {
                    out.push(ModelResponse::Decoded(d.slice(spec, start..start + r)));
                    start += r;
                }
            }
        }
        Ok(out)
    }
}

/// A failure of the model side (device error, executor shut down, ...).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("model evaluation failed: {message}")]
pub struct EvalError {
    /// What went wrong, for logs and the caller.
    pub message: String,
}

impl EvalError {
    /// An error with this message.
    pub fn new(message: impl Into<String>) -> Self {
        EvalError {
            message: message.into(),
        }
    }
}

/// Something that answers model requests synchronously: the model stack, or a fake for tests.
pub trait Evaluator {
    /// The sizes of the model.
    fn spec(&self) -> ModelSpec;
    /// Runs one batched request. Row `i` of the response answers row `i` of the request.
    fn evaluate(&mut self, request: &ModelRequest) -> Result<ModelResponse, EvalError>;
}

impl<E: Evaluator + ?Sized> Evaluator for &mut E {
    fn spec(&self) -> ModelSpec {
        (**self).spec()
    }
    fn evaluate(&mut self, request: &ModelRequest) -> Result<ModelResponse, EvalError> {
        (**self).evaluate(request)
    }
}
