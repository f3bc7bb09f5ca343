//! The fuzz target `request_validation` on stable Rust: every committed seed of
//! `fuzz/corpus/request_validation/`, then seeded mutations of them for 10 s
//! (`LMAP_FUZZ_REPLAY_SECS` changes it). docs/fuzzing.md.

#[path = "../../fuzz/replay.rs"]
mod replay;

use std::path::Path;

use lmap_server::service::fuzzing::request_validation;

#[test]
fn request_validation_corpus_and_mutations() {
    let corpus = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/request_validation");
    let (_, runs) = replay::replay(
        "request_validation",
        &corpus,
        request_validation,
        replay::budget(10.0),
        0x15,
    );
    assert!(runs > 0 || replay::budget(10.0).is_zero());
}

/// `cargo test -p lmap-server --test fuzz_corpus -- --ignored write_seeds`: writes the
/// generated seeds (`gen-*`) into the corpus directory.
#[test]
#[ignore]
fn write_seeds() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/request_validation");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, bytes) in lmap_server::service::fuzzing::seeds() {
        std::fs::write(dir.join(format!("gen-{name}")), bytes).unwrap();
    }
}
