//! `lmap-train` given a dataset file that crashes libhdf5 itself (docs/fuzzing.md, crash 6: a
//! corrupt symbol table / local heap segfaults `H5Dopen2`) fails with a clear error instead of
//! dying by the signal: the file is read first in a child process. These tests start the real
//! binary.

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_lmap-train");
const ENV: &str = "synthetic/PointMass-v0";

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lmap-corrupt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The HDF5 file of the committed fuzz input: its first byte is even (raw mode), the rest is
/// the file (models/src/fuzzing.rs, `dataset_validate`).
fn known_crash_file(dir: &Path) -> PathBuf {
    let input = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/known-crashes/dataset_validate/libhdf5-group-lookup-7d3e2d7b");
    let bytes = std::fs::read(&input).expect("the committed known-crash input");
    assert_eq!(bytes[0] & 1, 0, "a raw-mode input");
    let path = dir.join("corrupt.h5");
    std::fs::write(&path, &bytes[1..]).unwrap();
    path
}

fn vqvae(data: &Path, out: &Path, env: Option<&str>) -> Output {
    let mut c = Command::new(BIN);
    c.env("LMAP_THREADS", "1")
        .arg("vqvae")
        .arg("--data")
        .arg(data);
    c.arg("--out").arg(out).args(["--steps", "1", "--quiet"]);
    if let Some(env) = env {
        c.args(["--env", env]);
    }
    c.output().expect("lmap-train starts")
}

fn assert_contained(out: &Output, data: &Path) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.signal(),
        None,
        "lmap-train died by a signal; stderr: {stderr}"
    );
    assert!(!out.status.success(), "a corrupt file was accepted");
    let want = format!("{}: libhdf5 crashed reading it (signal ", data.display());
    assert!(stderr.contains(&want), "expected {want:?} in: {stderr}");
    assert!(stderr.contains("the file is corrupt"), "stderr: {stderr}");
}

#[test]
fn a_file_that_crashes_libhdf5_is_a_clear_error() {
    let dir = scratch("crash");
    let data = known_crash_file(&dir);
    // Without --env the first libhdf5 access is the metadata/env_id lookup, with it the reader.
    assert_contained(&vqvae(&data, &dir.join("ckpt-meta"), None), &data);
    assert_contained(&vqvae(&data, &dir.join("ckpt-env"), Some(ENV)), &data);
    assert!(!dir.join("ckpt-env").join("manifest.json").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_prior_checks_its_dataset_too() {
    let dir = scratch("prior");
    let good = dir.join("synth.h5");
    let ckpt = dir.join("ckpt");
    let ok = |args: &[&str]| {
        let out = Command::new(BIN)
            .env("LMAP_THREADS", "1")
            .args(args)
            .output()
            .expect("lmap-train starts");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let (g, c) = (good.to_str().unwrap(), ckpt.to_str().unwrap());
    ok(&["synth", "--out", g, "--steps", "600"]);
    ok(&[
        "vqvae",
        "--data",
        g,
        "--env",
        ENV,
        "--out",
        c,
        "--steps",
        "1",
        "--quiet",
        "--width",
        "32",
        "--heads",
        "2",
        "--layers",
        "1",
        "--eval-every",
        "1",
    ]);
    let data = known_crash_file(&dir);
    let out = Command::new(BIN)
        .env("LMAP_THREADS", "1")
        .args(["prior", "--ckpt", c, "--data"])
        .arg(&data)
        .args(["--steps", "1", "--quiet"])
        .output()
        .expect("lmap-train starts");
    assert_contained(&out, &data);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_refused_file_reports_the_readers_error() {
    let dir = scratch("refused");
    let data = dir.join("not-hdf5.h5");
    std::fs::write(&data, b"not an HDF5 file").unwrap();
    let out = vqvae(&data, &dir.join("ckpt"), Some(ENV));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "stderr: {stderr}");
    let want = format!(
        "Error: invalid dataset: {}: cannot open as HDF5",
        data.display()
    );
    assert!(stderr.contains(&want), "expected {want:?} in: {stderr}");
    assert!(!stderr.contains("libhdf5 crashed"), "stderr: {stderr}");
    std::fs::remove_dir_all(&dir).unwrap();
}
