//! Generated code of `proto/lmap/v1/planner.proto` (package `lmap.v1`): messages, the `Planner`
//! server trait and the tonic client.

#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("lmap.v1");

/// The encoded `FileDescriptorSet` of `lmap.v1`, for the reflection service.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("lmap_v1_descriptor");

/// Full name of the planner service (the health service reports it).
pub const SERVICE_NAME: &str = "lmap.v1.Planner";
