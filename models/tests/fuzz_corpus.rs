//! The fuzz targets `checkpoint_load` and `dataset_validate` on stable Rust: every committed
//! seed of `fuzz/corpus/<target>/`, then seeded mutations of them for 10 s each
//! (`LMAP_FUZZ_REPLAY_SECS` changes it). docs/fuzzing.md.
//!
//! `write_seeds` (ignored) regenerates the generated seeds from the entry points' encoders.

#[path = "../../fuzz/replay.rs"]
mod replay;

use std::path::{Path, PathBuf};
use std::time::Duration;

use lmap_models::checkpoint::{
    new_prior, new_vqvae, parameter_counts, write_manifest, MANIFEST_FILE,
};
use lmap_models::fuzzing::{
    checkpoint_load, checkpoint_seeds, dataset_seeds, dataset_validate, tiny_manifest,
};
use lmap_models::{Checkpoint, EnvConfig, ModelError, RawDataset, TokenDataset};
use tch::Device;

fn corpus(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../fuzz/corpus/{target}"))
}

#[test]
fn checkpoint_load_corpus_and_mutations() {
    let budget = replay::budget(10.0);
    let (_, runs) = replay::replay(
        "checkpoint_load",
        &corpus("checkpoint_load"),
        checkpoint_load,
        budget,
        0x15,
    );
    assert!(runs > 0 || budget.is_zero());
}

/// `dataset_validate` on structured inputs only (an odd first byte). Mutated raw HDF5 bytes reach
/// libhdf5's own segfaults (docs/fuzzing.md, finding 6), which no check in safe Rust can come
/// before and which `lmap-train` contains in a child process; in this process they would kill
/// the test binary. libFuzzer still mutates raw bytes (`fuzz/`), and the raw seeds are replayed.
fn structured_dataset_validate(data: &[u8]) {
    if data.first().is_some_and(|b| b % 2 == 1) {
        dataset_validate(data);
    }
}

#[test]
fn dataset_validate_corpus_and_mutations() {
    let corpus = corpus("dataset_validate");
    replay::replay(
        "dataset_validate",
        &corpus,
        dataset_validate,
        Duration::ZERO,
        0x15,
    );
    let budget = replay::budget(10.0);
    let (_, runs) = replay::replay(
        "dataset_validate",
        &corpus,
        structured_dataset_validate,
        budget,
        0x15,
    );
    assert!(runs > 0 || budget.is_zero());
}

fn numel(vs: &tch::nn::VarStore) -> u128 {
    vs.variables().values().map(|t| t.numel() as u128).sum()
}

#[test]
fn parameter_counts_are_those_of_the_networks() {
    let mut m = tiny_manifest();
    for (width, heads, layers, k, d, t) in [(2, 1, 1, 4, 2, 2), (24, 3, 2, 16, 8, 3)] {
        m.model.width = width;
        m.model.heads = heads;
        m.model.encoder_layers = layers;
        m.model.decoder_layers = layers + 1;
        m.model.prior_layers = layers;
        m.model.codebook_size = k;
        m.model.code_dim = d;
        m.shape.tokens_per_window = t;
        m.env.tokens_per_window = t;
        let (vqvae, prior) = parameter_counts(m.shape, &m.model);
        assert_eq!(vqvae, numel(&new_vqvae(&m, Device::Cpu).0), "{:?}", m.model);
        assert_eq!(prior, numel(&new_prior(&m, Device::Cpu).0), "{:?}", m.model);
    }
}

/// Found by `checkpoint_load`: a manifest whose model sizes are far larger than its weight
/// files made `Checkpoint::load` build the networks first (a libtorch allocation failure, a
/// panic in tch; sizes of a few tens of thousands are an out-of-memory kill instead).
#[test]
fn a_manifest_larger_than_its_weights_is_rejected_before_building_it() {
    let dir = tempfile::tempdir().unwrap();
    Checkpoint::untrained(tiny_manifest(), Device::Cpu)
        .unwrap()
        .save(dir.path())
        .unwrap();
    for width in [1usize << 40, 30_000] {
        let mut m = tiny_manifest();
        m.model.width = width;
        std::fs::remove_file(dir.path().join(MANIFEST_FILE)).unwrap();
        write_manifest(dir.path(), &m).unwrap();
        match Checkpoint::load(dir.path(), Device::Cpu) {
            Err(ModelError::Checkpoint(msg)) => assert!(
                msg.starts_with("vqvae.safetensors: ") && msg.contains("cannot hold"),
                "{msg}"
            ),
            other => panic!("width {width}: {other:?}"),
        }
    }
}

/// Found by `dataset_validate` (`regress-nonfinite-token`): finite values near ±f32::MAX passed
/// validation, then normalized to ±Inf (x − mean overflows f32), as did returns-to-go summing past
/// f32::MAX: tokens with Inf and NaN, named nowhere.
#[test]
fn values_that_overflow_once_normalized_are_rejected_naming_the_key() {
    let env = EnvConfig {
        env_id: "fuzz/Data-v0".into(),
        macro_len: 1,
        tokens_per_window: 2,
        discount: 1.0,
        termination_penalty: None,
        max_path_length: 10,
    };
    let m = f32::MAX;
    let data = |obs: Vec<f32>, rewards: Vec<f32>| RawDataset {
        obs_dim: 1,
        act_dim: 1,
        actions: vec![0.0; obs.len()],
        terminals: vec![false; obs.len()],
        timeouts: vec![false; obs.len()],
        observations: obs,
        rewards,
    };
    for (raw, key) in [
        (data(vec![m, -m, -m], vec![0.0; 3]), "observations: "),
        (data(vec![0.0; 3], vec![m, m, 0.0]), "rewards: "),
    ] {
        raw.validate().unwrap();
        match TokenDataset::new(&raw, &env) {
            Err(ModelError::Dataset(msg)) => assert!(msg.starts_with(key), "{msg}"),
            other => panic!("{key}{:?}", other.map(|t| t.len())),
        }
    }
}

/// Seen with `dataset_validate` (`gen-group-observations`): a group under a key that must be an
/// array was reported as missing.
#[test]
fn a_group_where_an_array_belongs_is_named_as_such() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data.h5");
    let file = hdf5::File::create(&path).unwrap();
    file.create_group("observations").unwrap();
    drop(file);
    match RawDataset::read_hdf5(&path, 10) {
        Err(ModelError::Dataset(msg)) => {
            assert!(msg.starts_with("observations: not a dataset in "), "{msg}")
        }
        other => panic!("{:?}", other.map(|d| d.len())),
    }
}

/// `cargo test -p lmap-models --test fuzz_corpus -- --ignored write_seeds`: writes the
/// generated seeds (`gen-*`) into the corpus directories.
#[test]
#[ignore]
fn write_seeds() {
    let sets = [
        (
            "checkpoint_load",
            checkpoint_seeds().expect("checkpoint seeds"),
        ),
        ("dataset_validate", dataset_seeds()),
    ];
    for (target, seeds) in sets {
        let dir = corpus(target);
        std::fs::create_dir_all(&dir).unwrap();
        for (name, bytes) in seeds {
            std::fs::write(dir.join(format!("gen-{name}")), bytes).unwrap();
        }
    }
}
