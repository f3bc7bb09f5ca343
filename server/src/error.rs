//! The errors of the service and their one mapping to `tonic::Status` (and to the `StreamError`
//! of `ActStream`). The status message always starts with the request field at fault; the field
//! and, where there is one, the reason travel in the trailing metadata `lmap-error-field` and
//! `lmap-error-reason` (see the header of `planner.proto`).

use lmap_planner::PlannerError;
use tonic::metadata::MetadataValue;
use tonic::{Code, Status};

use crate::proto;
use crate::service::settings::wire_name;

/// Trailing metadata key naming the request field at fault.
pub const FIELD_KEY: &str = "lmap-error-field";
/// Trailing metadata key with the machine-readable reason (NOT_FOUND, FAILED_PRECONDITION).
pub const REASON_KEY: &str = "lmap-error-reason";

/// Why an episode id is not (or no longer) open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Gone {
    /// Never seen (or forgotten).
    Unknown,
    /// Closed by `EndEpisode`.
    Ended,
    /// Idle for longer than the session TTL.
    Expired,
    /// Dropped to stay within the global node budget.
    Evicted,
}

impl Gone {
    /// The reason string of the wire contract.
    pub fn as_str(self) -> &'static str {
        match self {
            Gone::Unknown => "unknown",
            Gone::Ended => "ended",
            Gone::Expired => "expired",
            Gone::Evicted => "evicted",
        }
    }
}

/// Everything a call can fail with. Every variant names the request field at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServeError {
    /// A request field is malformed or out of range (INVALID_ARGUMENT).
    #[error("{field}: {message}")]
    Invalid {
        /// The field, as spelled in the proto (`overrides.depth`).
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// The request is larger than the configured limit (OUT_OF_RANGE, as tonic's own decoder).
    #[error("{field}: {message}")]
    TooLarge {
        /// The field (`request`, or the repeated field that is too long).
        field: String,
        /// Sizes.
        message: String,
    },
    /// The episode is not open (NOT_FOUND, reason unknown/ended/expired/evicted).
    #[error("episode_id: {id} is {}", reason.as_str())]
    NotFound {
        /// The episode id asked for.
        id: String,
        /// Why it is not open.
        reason: Gone,
    },
    /// No model of that name is served (NOT_FOUND, field `model`).
    #[error("model: no model named {name:?} is served (served: {})", served.join(", "))]
    NoSuchModel {
        /// The name asked for (already checked: at most 128 characters).
        name: String,
        /// The names served.
        served: Vec<String>,
    },
    /// `StartEpisode` with an id that is open (ALREADY_EXISTS).
    #[error("episode_id: {0} is already open")]
    AlreadyExists(String),
    /// Another Act of the episode is in flight (FAILED_PRECONDITION, reason busy).
    #[error("episode_id: {0} has another Act in flight")]
    Busy(String),
    /// A limit of the server is reached: sessions, queue (RESOURCE_EXHAUSTED).
    #[error("{field}: {message}")]
    Exhausted {
        /// The field whose request could not be admitted.
        field: &'static str,
        /// Which limit.
        message: String,
    },
    /// Not even a root decision could be made before the deadline (DEADLINE_EXCEEDED).
    #[error("budget_ms: no decision could be made within {0:.1} ms")]
    Deadline(f64),
    /// Missing or wrong bearer token (UNAUTHENTICATED).
    #[error("authorization: missing or wrong bearer token")]
    Unauthenticated,
    /// The server is warming up or draining (UNAVAILABLE).
    #[error("server: {0}")]
    Unavailable(String),
    /// A bug or a model failure; the request may be retried (INTERNAL).
    #[error("server: {0}")]
    Internal(String),
}

impl ServeError {
    /// An INVALID_ARGUMENT error on `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ServeError::Invalid {
            field: field.into(),
            message: message.into(),
        }
    }

    /// The gRPC code.
    pub fn code(&self) -> Code {
        match self {
            ServeError::Invalid { .. } => Code::InvalidArgument,
            ServeError::TooLarge { .. } => Code::OutOfRange,
            ServeError::NotFound { .. } | ServeError::NoSuchModel { .. } => Code::NotFound,
            ServeError::AlreadyExists(_) => Code::AlreadyExists,
            ServeError::Busy(_) => Code::FailedPrecondition,
            ServeError::Exhausted { .. } => Code::ResourceExhausted,
            ServeError::Deadline(_) => Code::DeadlineExceeded,
            ServeError::Unauthenticated => Code::Unauthenticated,
            ServeError::Unavailable(_) => Code::Unavailable,
            ServeError::Internal(_) => Code::Internal,
        }
    }

    /// The request field at fault (`lmap-error-field`).
    pub fn field(&self) -> &str {
        match self {
            ServeError::Invalid { field, .. } | ServeError::TooLarge { field, .. } => field,
            ServeError::NotFound { .. } | ServeError::AlreadyExists(_) | ServeError::Busy(_) => {
                "episode_id"
            }
            ServeError::NoSuchModel { .. } => "model",
            ServeError::Exhausted { field, .. } => field,
            ServeError::Deadline(_) => "budget_ms",
            ServeError::Unauthenticated => "authorization",
            ServeError::Unavailable(_) | ServeError::Internal(_) => "server",
        }
    }

    /// The reason (`lmap-error-reason`): NOT_FOUND's unknown/ended/expired/evicted, busy.
    pub fn reason(&self) -> Option<&'static str> {
        match self {
            ServeError::NotFound { reason, .. } => Some(reason.as_str()),
            ServeError::Busy(_) => Some("busy"),
            _ => None,
        }
    }

    /// The `StreamError` answering one `ActStream` message.
    pub fn to_stream_error(&self) -> proto::StreamError {
        proto::StreamError {
            code: self.code() as i32,
            message: self.to_string(),
            field: self.field().to_string(),
            reason: self.reason().unwrap_or_default().to_string(),
        }
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Status {
        let mut status = Status::new(e.code(), e.to_string());
        let md = status.metadata_mut();
        if let Ok(v) = MetadataValue::try_from(e.field()) {
            md.insert(FIELD_KEY, v);
        }
        if let Some(r) = e.reason() {
            md.insert(REASON_KEY, MetadataValue::from_static(r));
        }
        status
    }
}

/// The one mapping of planner errors: a config field becomes the `overrides.<field>` that carries
/// it on the wire (a config field with no wire form is the overrides as a whole, conflicting
/// with the server's settings); an input keeps its field; anything else is a bug or a model
/// failure (INTERNAL).
impl From<PlannerError> for ServeError {
    fn from(e: PlannerError) -> ServeError {
        match e {
            PlannerError::Config { field, reason } => match wire_name(field) {
                Some(wire) => ServeError::invalid(format!("overrides.{wire}"), reason),
                None => ServeError::invalid("overrides", format!("{field}: {reason}")),
            },
            PlannerError::Input { field, reason } => ServeError::invalid(field, reason),
            other => ServeError::Internal(other.to_string()),
        }
    }
}

/// tonic's decoder rejects some requests before any handler runs: too large (OUT_OF_RANGE) or
/// not parseable (tonic says INTERNAL, but a request that cannot be decoded is the client's
/// fault: INVALID_ARGUMENT). The code and message the service answers with instead, naming the
/// field (`request`) like every other error; None for any other status.
pub fn decoder_rejection(code: Code, message: &str) -> Option<(Code, String)> {
    let code = match code {
        Code::OutOfRange | Code::InvalidArgument => code,
        // prost's decode errors all read "failed to decode Protobuf message: ...".
        Code::Internal if message.contains("failed to decode Protobuf message") => {
            Code::InvalidArgument
        }
        _ => return None,
    };
    Some((code, format!("request: {message}")))
}

/// Short label of a gRPC code for metrics (`OK`, `INVALID_ARGUMENT`, ...).
pub fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}
