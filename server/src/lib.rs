//! lmap-server: the model executor, sessions and the gRPC service, built on the pure search of
//! [`lmap_planner`] and the models of [`lmap_models`].
//!
//! Threads: tokio runs the gRPC handlers (validation, sessions, deadlines); one OS thread (the
//! planner thread, [`executor`]) owns the evaluator and runs every search's tree code, merging
//! the model requests of all active decisions into one forward pass per request kind.

pub mod config;
pub mod connections;
pub mod error;
pub mod executor;
pub mod layer;
pub mod metrics;
pub mod model;
pub mod proto;
pub mod repository;
pub mod server;
pub mod service;
pub mod sessions;
