//! The dataset reader: raw HDF5 bytes, or arrays decoded from the input and written with the
//! hdf5 crate → RawDataset::read_hdf5 and TokenDataset::new (lmap_models::fuzzing).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lmap_models::fuzzing::dataset_validate(data));
