//! Bad files get clear errors that name the problem.

mod common;

use std::path::Path;

use lmap_models::checkpoint::{
    new_prior, new_vqvae, save_tensors, write_manifest, PRIOR_FILE, VQVAE_FILE,
};
use lmap_models::dataset::{RawDataset, TokenDataset};
use lmap_models::synthetic::point_mass;
use lmap_models::vqvae::VqLossConfig;
use lmap_models::{Checkpoint, Manifest};
use tch::Device;

fn write_untrained_checkpoint(dir: &Path) -> Manifest {
    let raw = point_mass(500, 60, 1);
    let data = TokenDataset::new(&raw, &common::point_mass_env()).unwrap();
    let mut m = Manifest::new(
        common::point_mass_env(),
        data.shape,
        common::tiny_model(),
        VqLossConfig::default(),
        data.normalizer.clone(),
    );
    let record = lmap_models::checkpoint::TrainingRecord {
        dataset: "x".into(),
        dataset_digest: "sha256:x".into(),
        steps: 0,
        seed: 0,
        batch_size: 1,
        learning_rate: 0.0,
        final_losses: Default::default(),
        tokens_per_second: 0.0,
        wall_seconds: 0.0,
        cpu_seconds: 0.0,
    };
    m.vqvae = Some(record.clone());
    m.prior = Some(record);
    let (vs, _) = new_vqvae(&m, Device::Cpu);
    save_tensors(&vs, &dir.join(VQVAE_FILE)).unwrap();
    let (vs, _) = new_prior(&m, Device::Cpu);
    save_tensors(&vs, &dir.join(PRIOR_FILE)).unwrap();
    write_manifest(dir, &m).unwrap();
    m
}

fn load_err(dir: &Path) -> String {
    Checkpoint::load(dir, Device::Cpu).unwrap_err().to_string()
}

#[test]
fn a_valid_checkpoint_loads() {
    let dir = tempfile::tempdir().unwrap();
    write_untrained_checkpoint(dir.path());
    Checkpoint::load(dir.path(), Device::Cpu).unwrap();
}

#[test]
fn a_manifest_that_disagrees_with_the_tensors_names_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = write_untrained_checkpoint(dir.path());
    m.model.width = 48;
    write_manifest(dir.path(), &m).unwrap();
    let err = load_err(dir.path());
    assert!(
        err.contains("vqvae.safetensors") && err.contains("shape"),
        "{err}"
    );
    assert!(
        err.contains("decoder") || err.contains("encoder") || err.contains("codebook"),
        "{err}"
    );
}

#[test]
fn a_manifest_with_a_wrong_normalization_length_names_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = write_untrained_checkpoint(dir.path());
    m.normalization.obs_std.pop();
    write_manifest(dir.path(), &m).unwrap();
    let err = load_err(dir.path());
    assert!(err.contains("normalization.obs_std"), "{err}");
}

#[test]
fn a_truncated_weight_file_is_reported_by_name() {
    let dir = tempfile::tempdir().unwrap();
    write_untrained_checkpoint(dir.path());
    let path = dir.path().join(PRIOR_FILE);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_err(dir.path());
    assert!(
        err.contains("prior.safetensors") && err.contains("truncated"),
        "{err}"
    );
}

#[test]
fn a_missing_manifest_field_is_named() {
    let dir = tempfile::tempdir().unwrap();
    write_untrained_checkpoint(dir.path());
    let path = dir.path().join("manifest.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v.as_object_mut().unwrap().remove("normalization");
    std::fs::write(&path, v.to_string()).unwrap();
    let err = load_err(dir.path());
    assert!(err.contains("normalization"), "{err}");
}

fn write_raw_hdf5(path: &Path, edit: impl FnOnce(&hdf5::File)) {
    let raw = point_mass(200, 60, 2);
    raw.write_hdf5(path).unwrap();
    let file = hdf5::File::open_rw(path).unwrap();
    edit(&file);
}

fn read_err(path: &Path) -> String {
    RawDataset::read_hdf5(path, 1000).unwrap_err().to_string()
}

#[test]
fn a_dataset_round_trips_through_hdf5() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    let raw = point_mass(300, 60, 2);
    raw.write_hdf5(&path).unwrap();
    assert_eq!(RawDataset::read_hdf5(&path, 1000).unwrap(), raw);
}

#[test]
fn an_hdf5_file_with_a_nan_names_the_key_and_step() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    write_raw_hdf5(&path, |f| {
        let ds = f.dataset("actions").unwrap();
        let mut v: Vec<f32> = ds.read_raw().unwrap();
        v[2 * 17] = f32::NAN;
        ds.write_raw(&v).unwrap();
    });
    let err = read_err(&path);
    assert!(err.contains("actions") && err.contains("step 17"), "{err}");
}

#[test]
fn an_hdf5_file_with_a_missing_key_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    write_raw_hdf5(&path, |f| f.unlink("rewards").unwrap());
    let err = read_err(&path);
    assert!(err.contains("rewards") && err.contains("missing"), "{err}");
}

#[test]
fn an_hdf5_file_with_inconsistent_lengths_names_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    write_raw_hdf5(&path, |f| {
        f.unlink("terminals").unwrap();
        f.new_dataset::<bool>()
            .shape([150])
            .create("terminals")
            .unwrap()
            .write_raw(&[false; 150])
            .unwrap();
    });
    let err = read_err(&path);
    assert!(
        err.contains("terminals") && err.contains("inconsistent"),
        "{err}"
    );
}

#[test]
fn missing_time_outs_are_synthesized() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    write_raw_hdf5(&path, |f| {
        f.unlink("timeouts").unwrap();
        f.unlink("terminals").unwrap();
        let mut terminals = [false; 200];
        terminals[119] = true;
        f.new_dataset::<bool>()
            .shape([200])
            .create("terminals")
            .unwrap()
            .write_raw(&terminals)
            .unwrap();
    });
    let d = RawDataset::read_hdf5(&path, 50).unwrap();
    let at: Vec<usize> = (0..d.len()).filter(|&i| d.timeouts[i]).collect();
    // Every 50 steps, restarting after the terminal at 119.
    assert_eq!(at, vec![49, 99, 169]);
}

#[test]
fn an_hdf5_dataset_claiming_more_values_than_the_file_holds_is_refused_before_reading() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    // A chunked dataset never written: its header claims 2^36 × 4 floats in a file of kilobytes
    // (found by the dataset_validate fuzzer as an allocation abort).
    write_raw_hdf5(&path, |f| {
        f.unlink("observations").unwrap();
        f.new_dataset::<f32>()
            .chunk((1024, 4))
            .shape((1usize << 36, 4))
            .create("observations")
            .unwrap();
    });
    let e = read_err(&path);
    assert!(e.contains("observations: shape"), "{e}");
    assert!(e.contains("more values than"), "{e}");
}

/// Replaces the one occurrence of `from` in the file's bytes by `to` (a header field of a file
/// written here: v1 object headers carry no checksum, so an edited header still opens).
fn patch_hdf5(path: &Path, from: &[u8], to: &[u8]) {
    let mut bytes = std::fs::read(path).unwrap();
    let at = bytes
        .windows(from.len())
        .position(|w| w == from)
        .expect("the field to patch");
    bytes[at..at + to.len()].copy_from_slice(to);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_compact_hdf5_dataset_smaller_than_its_shape_is_refused_before_reading() {
    // Found by the dataset_validate fuzzer as a segmentation fault in libhdf5 1.10
    // (H5D__contig_read → H5D__select_read → H5VM_memcpyvv): a compact dataset's values live in
    // its header, and libhdf5 copies as many bytes as the dataspace needs out of a buffer of the
    // size the layout message records. Here 60 bytes of values under a [4000000, 3] dataspace.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    {
        let f = hdf5::File::create(&path).unwrap();
        let v: Vec<f32> = (0..15).map(|i| i as f32).collect();
        f.new_dataset::<f32>()
            .shape([5, 3])
            .layout(hdf5::dataset::Layout::Compact)
            .create("observations")
            .unwrap()
            .write_raw(&v)
            .unwrap();
    }
    let dims = |n: u64| [n.to_le_bytes(), 3u64.to_le_bytes()].concat();
    // The dataspace message's dimensions (the first match; its maximum dimensions follow).
    patch_hdf5(&path, &dims(5), &dims(4_000_000));
    let e = read_err(&path);
    assert!(
        e.contains("observations: compact storage of 60 bytes"),
        "{e}"
    );
}

#[test]
fn an_hdf5_float_type_of_absurd_size_is_refused_before_reading() {
    // Found by the dataset_validate fuzzer as an out-of-memory abort: a float datatype whose
    // header claims 4294967295-byte values made libhdf5 allocate (and zero) conversion buffers
    // of that size in H5Dread.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("d.hdf5");
    write_raw_hdf5(&path, |f| {
        f.unlink("observations").unwrap();
        f.new_dataset::<f64>()
            .shape([200, 2])
            .create("observations")
            .unwrap();
    });
    // The only IEEE float64 (LE) datatype message: class 1 version 1, bit field, size 8.
    patch_hdf5(
        &path,
        &[0x11, 0x20, 0x3f, 0x00, 8, 0, 0, 0, 0, 0, 64, 0],
        &[0x11, 0x20, 0x3f, 0x00, 0xff, 0xff, 0xff, 0xff],
    );
    let e = read_err(&path);
    assert!(
        e.contains("observations: a datatype of 4294967295-byte values"),
        "{e}"
    );
}
