//! Errors of the planner.

use super::model::EvalError;

/// Everything that can go wrong in a search. Each variant names the offending field or step.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlannerError {
    /// A [`super::PlannerConfig`] field is out of range.
    #[error("invalid planner config: {field}: {reason}")]
    Config {
        /// The field, as spelled in the serialized config.
        field: &'static str,
        /// Why it was rejected.
        reason: String,
    },
    /// A caller input (observation, spec, begin_decision argument) is invalid.
    #[error("invalid input: {field}: {reason}")]
    Input {
        /// The argument or field.
        field: &'static str,
        /// Why it was rejected.
        reason: String,
    },
    /// A model response does not match the request it answers (shape, kind, non-finite values).
    #[error("bad model response: {0}")]
    Response(String),
    /// The poll protocol was not followed (a response where none was expected, or the reverse).
    #[error("poll protocol violated: {0}")]
    Protocol(&'static str),
    /// The evaluator failed.
    #[error(transparent)]
    Eval(#[from] EvalError),
}
