//! `lmap-train import-official`: the official L-MAP code's state dicts imported through lmap's
//! own networks and inference engine reproduce the official models' outputs (fixture:
//! tests/fixtures/official/, produced by the official code; see its README), and state dicts
//! that do not fit are refused with the tensor's name.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use lmap_models::inference::InferenceOptions;
use lmap_models::official::{import_official, ImportOptions, StateDict, Statistics};
use lmap_models::{Checkpoint, InferenceModel, Normalizer};
use tch::{Device, Kind, Tensor};

const TOL: f64 = 1e-4;

/// The committed fixture, or another one made by its generator (`LMAP_OFFICIAL_FIXTURE=DIR`,
/// e.g. at the paper's sizes, too large to commit).
fn fixture(name: &str) -> PathBuf {
    match std::env::var_os("LMAP_OFFICIAL_FIXTURE") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/official"),
    }
    .join(name)
}

/// The sizes the generator recorded in fixture.json.
fn size(key: &str) -> usize {
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("fixture.json")).unwrap()).unwrap();
    info["sizes"][key].as_u64().unwrap() as usize
}

fn stats() -> Normalizer {
    serde_json::from_str(&std::fs::read_to_string(fixture("stats.json")).unwrap()).unwrap()
}

fn options() -> ImportOptions {
    ImportOptions {
        env_id: "hopper-medium-replay-v2".into(),
        family: None,
        heads: Some(4),
        any_size: true,
    }
}

fn state_dicts() -> (StateDict, StateDict) {
    (
        StateDict::read(&fixture("state_3.pt")).unwrap(),
        StateDict::read(&fixture("prior_state_3.pt")).unwrap(),
    )
}

fn import(vq: StateDict, prior: StateDict) -> Result<Checkpoint, lmap_models::ModelError> {
    import_official(
        vq,
        prior,
        Statistics::Explicit {
            stats: stats(),
            name: "stats.json".into(),
        },
        &options(),
    )
}

/// The imported checkpoint, written and loaded back the way the server loads it.
fn imported(dir: &Path) -> Checkpoint {
    let (vq, prior) = state_dicts();
    import(vq, prior).unwrap().save(dir).unwrap();
    Checkpoint::load(dir, Device::Cpu).unwrap()
}

fn outputs() -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(fixture("outputs.safetensors"))
        .unwrap()
        .into_iter()
        .collect()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double))
        .abs()
        .max()
        .double_value(&[])
}

fn close(what: &str, got: &Tensor, want: &Tensor) -> f64 {
    let d = max_diff(got, want);
    let scale = want.abs().max().to_kind(Kind::Double).double_value(&[]);
    eprintln!("{what}: max |lmap - official| = {d:.3e} (max |official| = {scale:.3e})");
    // The committed fixture: 1e-4 absolute. Another one (the paper's width, whose activations
    // reach the hundreds): 1e-4 relative to the largest official value.
    let tol = match std::env::var_os("LMAP_OFFICIAL_FIXTURE") {
        Some(_) => TOL * scale.max(1.0),
        None => TOL,
    };
    assert!(d <= tol, "{what}: max abs difference {d} > {tol}");
    d
}

fn vec_f32(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().reshape([-1])).unwrap()
}

#[test]
fn imported_networks_reproduce_the_official_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = imported(dir.path());
    let m = &ckpt.manifest;
    assert_eq!(
        (m.shape.obs_dim, m.shape.act_dim, m.shape.tokens_per_window),
        (11, 3, 2)
    );
    assert_eq!(
        (m.model.width, m.model.codebook_size, m.model.code_dim),
        (size("E"), size("K"), size("code_dim"))
    );
    assert_eq!(m.planner["compat"], "official");
    let out = outputs();
    tch::no_grad(|| {
        // Encoder: the bare encoder on [tokens ; terminal], and the codes of the masked path.
        let tokens = &out["enc_tokens"];
        let terminals = &out["enc_terminals"];
        let input = Tensor::cat(&[tokens.shallow_clone(), terminals.unsqueeze(-1)], -1);
        close(
            "encoder ze",
            &ckpt.vqvae.encode(&input, false),
            &out["enc_ze"],
        );
        let live = terminals.zeros_like();
        let masked = lmap_models::vqvae::VqVae::mask_returns(tokens);
        let masked_input = Tensor::cat(&[masked, live.unsqueeze(-1)], -1);
        close(
            "encoder ze (returns masked)",
            &ckpt.vqvae.encode(&masked_input, false),
            &out["enc_ze_masked"],
        );
        let codes = ckpt.vqvae.codes(tokens, &live);
        assert_eq!(
            Vec::<i64>::try_from(codes.reshape([-1])).unwrap(),
            Vec::<i64>::try_from(out["enc_codes"].reshape([-1])).unwrap(),
            "nearest codes"
        );

        // Decoder (vqvae.rs) on (s, z0, z1).
        let states = &out["dec_states"];
        let dcodes = &out["dec_codes"];
        let dec = ckpt.vqvae.decode_codes(states, dcodes);
        close("decoder output", &dec, &out["dec_out"]);

        // Prior (prior.rs).
        let pstates = &out["prior_states"];
        let pcodes = &out["prior_codes"];
        close(
            "prior logits p(z0|s)",
            &ckpt.prior.logits(None, pstates, false),
            &out["prior_logits0"],
        );
        close(
            "prior logits p(z1|z0,s)",
            &ckpt.prior.logits(Some(pcodes), pstates, false),
            &out["prior_logits1"],
        );
    });

    // The server's path: the inference engine over the loaded checkpoint, with every option
    // (shared prefixes, duplicate merging) off and on.
    let norm = ckpt.manifest.normalization.clone();
    for options in [InferenceOptions::full_work(), InferenceOptions::default()] {
        let model = InferenceModel::with_options(
            Checkpoint::load(dir.path(), Device::Cpu).unwrap(),
            options,
        );
        let tag = if options.share_prefixes {
            "engine, shared"
        } else {
            "engine, full"
        };
        let pstates = vec_f32(&out["prior_states"]);
        let p0 = model.code_probs(&pstates).unwrap();
        let want0 = out["prior_logits0"].select(1, 0).softmax(-1, Kind::Float);
        close(
            &format!("{tag}: p(z0|s)"),
            &Tensor::from_slice(&p0),
            &want0.reshape([-1]),
        );
        let pcodes: Vec<u32> = vec_f32(&out["prior_codes"].to_kind(Kind::Float))
            .iter()
            .map(|&c| c as u32)
            .collect();
        let p1 = model.outcome_probs(&pstates, &pcodes).unwrap();
        let want1 = out["prior_logits1"].select(1, 1).softmax(-1, Kind::Float);
        close(
            &format!("{tag}: p(z1|z0,s)"),
            &Tensor::from_slice(&p1),
            &want1.reshape([-1]),
        );

        let states = vec_f32(&out["dec_states"]);
        let codes = out["dec_codes"].to_kind(Kind::Float);
        let z0: Vec<u32> = vec_f32(&codes.select(1, 0))
            .iter()
            .map(|&c| c as u32)
            .collect();
        let z1: Vec<u32> = vec_f32(&codes.select(1, 1))
            .iter()
            .map(|&c| c as u32)
            .collect();
        let d = model.decode(&states, &z0, Some(&z1)).unwrap();
        let dec = &out["dec_out"];
        let (o, ma) = (11, 9);
        let col = |t: i64, at: i64, len: i64| dec.select(1, t).narrow(-1, at, len).reshape([-1]);
        let f = |v: &Vec<f32>| Tensor::from_slice(v);
        close(&format!("{tag}: decoded R0"), &f(&d.r0), &col(0, 0, 1));
        close(&format!("{tag}: decoded s0"), &f(&d.s0), &col(0, 1, o));
        let raw0 = Tensor::from_slice(&norm.denormalize_actions(&vec_f32(&col(0, 1 + o, ma))));
        close(
            &format!("{tag}: decoded macro0 (raw units)"),
            &f(&d.macro0),
            &raw0,
        );
        close(&format!("{tag}: decoded R1"), &f(&d.r1), &col(1, 0, 1));
        close(&format!("{tag}: decoded s1"), &f(&d.s1), &col(1, 1, o));
        close(
            &format!("{tag}: decoded p_terminal"),
            &f(&d.p_term),
            &col(1, 1 + o + ma, 1),
        );
    }
}

fn refused(vq: StateDict, prior: StateDict) -> String {
    match import(vq, prior) {
        Ok(_) => panic!("the import was not refused"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_missing_tensor_is_refused_by_name() {
    let (mut vq, prior) = state_dicts();
    vq.tensors.remove("model.encoder.1.attn.key.weight");
    let e = refused(vq, prior);
    assert!(
        e.contains("state_3.pt")
            && e.contains("model.encoder.1.attn.key.weight")
            && e.contains("missing"),
        "{e}"
    );
    let (vq, mut prior) = state_dicts();
    prior.tensors.remove("head.weight");
    let e = refused(vq, prior);
    assert!(
        e.contains("prior_state_3.pt") && e.contains("head.weight"),
        "{e}"
    );
}

#[test]
fn a_misshapen_tensor_is_refused_by_name() {
    let (vq, mut prior) = state_dicts();
    prior.tensors.insert(
        "blocks.0.attn.query.weight".into(),
        Tensor::zeros([32, 31], (Kind::Float, Device::Cpu)),
    );
    let e = refused(vq, prior);
    assert!(
        e.contains("blocks.0.attn.query.weight") && e.contains("[32, 31]"),
        "{e}"
    );
    let (mut vq, prior) = state_dicts();
    vq.tensors.insert(
        "model.decoder.0.mlp.2.bias".into(),
        Tensor::zeros([31], (Kind::Float, Device::Cpu)),
    );
    let e = refused(vq, prior);
    assert!(e.contains("model.decoder.0.mlp.2.bias"), "{e}");
}

#[test]
fn an_unexpected_tensor_or_a_non_causal_mask_is_refused_by_name() {
    let (mut vq, prior) = state_dicts();
    vq.tensors.insert(
        "model.latent_pooling.query".into(),
        Tensor::zeros([1, 2, 32], (Kind::Float, Device::Cpu)),
    );
    let e = refused(vq, prior);
    assert!(
        e.contains("unexpected tensor model.latent_pooling.query"),
        "{e}"
    );
    let (vq, mut prior) = state_dicts();
    prior.tensors.insert(
        "blocks.1.attn.mask".into(),
        Tensor::ones([1, 1, 6, 6], (Kind::Float, Device::Cpu)),
    );
    let e = refused(vq, prior);
    assert!(
        e.contains("blocks.1.attn.mask") && e.contains("causal"),
        "{e}"
    );
}

#[test]
fn family_sizes_are_checked_unless_any_size() {
    let (vq, prior) = state_dicts();
    let e = import_official(
        vq,
        prior,
        Statistics::Explicit {
            stats: stats(),
            name: "stats.json".into(),
        },
        &ImportOptions {
            any_size: false,
            ..options()
        },
    )
    .expect_err("a width-32 model is not the official base config")
    .to_string();
    assert!(
        e.contains("width") && e.contains("512") && e.contains("--any-size"),
        "{e}"
    );
}

#[test]
fn a_file_that_is_no_state_dict_is_refused_by_name() {
    let e = match StateDict::read(&fixture("stats.json")) {
        Ok(_) => panic!("a JSON file was read as a state dict"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("stats.json") && e.contains("state dict"), "{e}");
}
