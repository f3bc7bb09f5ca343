//! Every shipped model in `models/zoo/` loads, was trained on the data its card names, and says where
//! it came from.

use std::path::{Path, PathBuf};

use lmap_models::{Checkpoint, EnvConfig};
use tch::Device;

fn zoo() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("zoo");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("models/zoo exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    dirs
}

#[test]
fn every_shipped_model_loads_and_documents_its_provenance() {
    let dirs = zoo();
    assert!(
        dirs.iter().any(|d| d.ends_with("hopper-mod")),
        "the default model is shipped"
    );
    for dir in dirs {
        let name = dir.display();
        let ckpt = Checkpoint::load(&dir, Device::Cpu).unwrap_or_else(|e| panic!("{name}: {e}"));
        let m = &ckpt.manifest;
        // Tokens were made the way the environment family prescribes (a hand edit would show here).
        assert_eq!(
            m.env,
            EnvConfig::for_env(&m.env.env_id).unwrap(),
            "{name}: env config"
        );
        let (vq, prior) = (m.vqvae.as_ref().unwrap(), m.prior.as_ref().unwrap());
        assert_eq!(
            vq.dataset, prior.dataset,
            "{name}: both networks saw the same file"
        );
        assert_eq!(vq.dataset_digest, prior.dataset_digest, "{name}");
        assert!(vq.dataset_digest.starts_with("sha256:"), "{name}");
        let card = std::fs::read_to_string(dir.join("MODEL_CARD.md"))
            .unwrap_or_else(|e| panic!("{name}/MODEL_CARD.md: {e}"));
        let stem = vq.dataset.trim_end_matches(".hdf5");
        assert!(
            card.contains(stem),
            "{name}: the model card names its dataset {stem}"
        );
        assert!(
            !m.notes.is_empty(),
            "{name}: manifest notes say where it came from"
        );
        // Planner defaults change what its episodes do: the card says which and why.
        for key in m.planner.keys() {
            assert!(
                card.contains(key.as_str()),
                "{name}: the model card explains planner.{key}"
            );
        }
    }
}
