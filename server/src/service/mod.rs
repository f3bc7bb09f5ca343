//! The `lmap.v1.Planner` service.
//!
//! - [`core`]: what each call does: validation, overrides, episodes, the Act path to the
//!   planner thread and back ([`Core`]).
//! - [`settings`]: the one table of planner settings on the wire.
//! - [`grpc`]: the tonic plumbing ([`PlannerService`]: spans, auth, `grpc-timeout`, streams).
//! - [`fuzzing`]: the validation of every request as one entry point over bytes (fuzz targets).
//!
//! Every error is a [`crate::error::ServeError`], mapped to a status in one place
//! ([`crate::error`]).

pub mod core;
pub mod fuzzing;
pub mod grpc;
pub mod settings;

pub use self::core::{validate_episode_id, Core, ModelIdentity, ObsNormalizer};
pub use grpc::{parse_grpc_timeout, PlannerService};
pub use settings::{apply_overrides, settings_of};
