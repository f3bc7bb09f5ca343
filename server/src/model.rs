//! The planner's [`Evaluator`] backed by a loaded L-MAP checkpoint's packed weights (shared by
//! every planner thread) and its own work counters.

use lmap_models::transformer::block_flops_per_token;
use lmap_models::Inference;

use lmap_planner::{EvalError, Evaluator, ModelRequest, ModelResponse, ModelSpec, RequestKind};

/// A checkpoint answering planner requests; one per planner thread (its counters are not
/// shared), the weights shared.
pub struct ModelEvaluator {
    pub model: Inference,
}

impl ModelEvaluator {
    /// From an [`Inference`] or a whole [`lmap_models::InferenceModel`] (whose checkpoint is
    /// then dropped: serving needs only the packed weights).
    pub fn new(model: impl Into<Inference>) -> Self {
        Self {
            model: model.into(),
        }
    }

    /// Floating-point operations of one row of a request of this kind (matrix products only:
    /// blocks, prior head, decoder mixing and prediction layers).
    pub fn flops_per_row(&self, kind: RequestKind) -> f64 {
        let m = &self.model.manifest();
        let (e, k) = (m.model.width as f64, m.model.codebook_size as f64);
        let prior_token = block_flops_per_token(m.model.prior_layers, m.model.width) + 2.0 * e * k;
        let decoder_token = block_flops_per_token(m.model.decoder_layers, m.model.width)
            + 2.0 * (m.shape.obs_dim + m.model.code_dim) as f64 * e
            + 2.0 * e * m.shape.output_dim() as f64;
        match kind {
            RequestKind::CodeProbs => prior_token,
            RequestKind::OutcomeProbs => 2.0 * prior_token,
            RequestKind::DecodeOne => decoder_token,
            RequestKind::DecodeTwo => 2.0 * decoder_token,
        }
    }
}

impl Evaluator for ModelEvaluator {
    fn spec(&self) -> ModelSpec {
        let m = &self.model.manifest();
        ModelSpec {
            obs_dim: m.shape.obs_dim,
            act_dim: m.shape.act_dim,
            macro_len: m.shape.macro_len,
            codebook_size: m.model.codebook_size,
        }
    }

    fn evaluate(&mut self, request: &ModelRequest) -> Result<ModelResponse, EvalError> {
        let err = |e: lmap_models::ModelError| EvalError::new(e.to_string());
        match request {
            ModelRequest::CodeProbs { states } => self
                .model
                .code_probs(states)
                .map(ModelResponse::Probs)
                .map_err(err),
            ModelRequest::OutcomeProbs { states, codes } => self
                .model
                .outcome_probs(states, codes)
                .map(ModelResponse::Probs)
                .map_err(err),
            ModelRequest::Decode {
                states,
                codes,
                outcomes,
                with_spread,
            } => if *with_spread {
                self.model
                    .decode_with_spread(states, codes, outcomes.as_deref())
            } else {
                self.model.decode(states, codes, outcomes.as_deref())
            }
            .map(ModelResponse::Decoded)
            .map_err(err),
        }
    }
}
