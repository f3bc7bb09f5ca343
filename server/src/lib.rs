//! lmap-server: the planner (pure search over an [`planner::Evaluator`]), and, built on it, the
//! model executor, sessions and the gRPC service.
//!
//! Threads: tokio runs the gRPC handlers (validation, sessions, deadlines); one OS thread (the
//! planner thread, [`executor`]) owns the evaluator and runs every search's tree code, merging
//! the model requests of all active decisions into one forward pass per request kind.

pub mod config;
pub mod error;
pub mod executor;
pub mod layer;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod proto;
pub mod server;
pub mod service;
pub mod sessions;
