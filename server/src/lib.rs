//! lmap-server: the planner (pure search over an [`planner::Evaluator`]), and, built on it, the
//! model executor, sessions and the gRPC service.

pub mod model;
pub mod planner;
