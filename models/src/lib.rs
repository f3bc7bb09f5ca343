//! lmap-models
