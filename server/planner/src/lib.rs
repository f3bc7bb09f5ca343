//! lmap-planner, the L-MAP planner: pre-construction of a latent search space and Monte Carlo tree search over
//! VQ-VAE codes (ALGORITHM §4–5). A pure library: no I/O, no threads, no async runtime, no tch.
//!
//! # Driving a search
//!
//! An [`EpisodeSearch`] holds the warm state of one episode (seeded RNG, tree, cached decodes).
//! Per decision:
//!
//! ```text
//! search.begin_decision(&obs_normalized, deadline, iteration_cap, executed_actions)?;
//! let mut resp = None;
//! loop {
//!     match search.poll(resp.take())? {
//!         Poll::NeedModel(req) => resp = Some(/* evaluate req, maybe merged with others */),
//!         Poll::Done(decision) => break decision,
//!     }
//! }
//! ```
//!
//! [`plan`] / [`decide`] do exactly this with a synchronous [`Evaluator`]. An executor serving many
//! searches collects one pending [`ModelRequest`] from each, groups them by
//! [`ModelRequest::kind`], merges each group with [`ModelRequest::concat`] (optionally cutting it
//! into chunks with [`ModelRequest::slice`]), runs one forward pass per group, cuts the response
//! back with [`ModelResponse::split`] using each request's [`ModelRequest::rows`], and polls each
//! search with its part. Rows are independent and all sampling happens inside the search with
//! its own RNG, so the merge changes nothing in any search.
//!
//! # Storage
//!
//! Trees are arenas of decision nodes and chance nodes linked by `u32` indices; states are
//! interned by exact bit pattern in one `[n_states, obs_dim]` buffer; decode tables are
//! struct-of-arrays over entries (`[n_entries]`, `[n_entries, L·A]`) and outcomes
//! (`[n_entries, N]`).

// Shapes are written `[n, obs_dim]` in field docs; they are not intra-doc links.
#![allow(rustdoc::broken_intra_doc_links)]

mod clock;
mod config;
mod error;
pub mod fake;
mod model;
mod sampling;
mod search;
mod store;
mod tree;

pub use clock::{Clock, ManualClock, SystemClock};
pub use config::{
    parse_sets, Compat, OverlayError, PlannerConfig, PlannerMode, Selection, SupportMeasure,
    ValueBackup, OFFICIAL_EXPLORATION, OFFICIAL_TREE_DISCOUNT,
};
pub use error::PlannerError;
pub use model::{
    DecodedBatch, EvalError, Evaluator, ModelRequest, ModelResponse, ModelSpec, RequestKind,
};
pub use search::{decide, plan, CallStats, Decision, EpisodeSearch, ModelCalls, Poll, SearchStats};
pub use tree::{ChanceSnapshot, DecisionSnapshot, TreeSnapshot};
