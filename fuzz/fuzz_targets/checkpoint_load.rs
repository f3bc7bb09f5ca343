//! The checkpoint loader: manifest.json and safetensors bytes → read_manifest, Manifest::validate,
//! read_named_tensors, Checkpoint::load (lmap_models::fuzzing).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lmap_models::fuzzing::checkpoint_load(data));
