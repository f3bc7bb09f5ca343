//! VQ-VAE, codebook, prior and training behaviour on small models.

mod common;

use lmap_models::config::TokenShape;
use lmap_models::dataset::TokenDataset;
use lmap_models::synthetic::point_mass;
use lmap_models::train::{
    encode_windows, eval_prior, eval_vqvae, train_prior, train_vqvae, TrainConfig,
};
use lmap_models::vqvae::{VqLossConfig, VqVae};
use lmap_models::{Checkpoint, Manifest};
use tch::{nn, Device, Kind, Tensor};

fn shape() -> TokenShape {
    TokenShape {
        obs_dim: 4,
        act_dim: 2,
        macro_len: 3,
        tokens_per_window: 2,
    }
}

#[test]
fn the_code_of_a_token_does_not_change_when_only_its_return_changes() {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let model = VqVae::new(&vs.root(), shape(), &common::tiny_model());
    let d = shape().token_dim() as i64;
    let tokens = Tensor::randn([64, 2, d], (Kind::Float, Device::Cpu));
    let terminal = Tensor::zeros([64, 2], (Kind::Float, Device::Cpu));
    let before = model.codes(&tokens, &terminal);
    let changed = tokens.copy();
    changed
        .narrow(2, 0, 1)
        .copy_(&(Tensor::randn([64, 2, 1], (Kind::Float, Device::Cpu)) * 10.0));
    let after = model.codes(&changed, &terminal);
    assert!(before.equal(&after));
    // ... while changing a state does change some codes (the test can fail).
    let moved = tokens.copy();
    moved
        .narrow(2, 1, 4)
        .copy_(&(Tensor::randn([64, 2, 4], (Kind::Float, Device::Cpu)) * 10.0));
    assert!(!before.equal(&model.codes(&moved, &terminal)));
}

/// A tiny VQ-VAE and a batch: `losses(shift, tau)` gives the decoder's reconstruction and
/// window-return terms at tokens whose return column is the model's own prediction moved by
/// `shift` (the return's error is exactly `shift` on every token). One model and one batch for
/// every call: tests in this binary share tch's random generator.
fn return_error_losses() -> impl Fn(f64, f64) -> (f64, f64) {
    let vs = nn::VarStore::new(Device::Cpu);
    let model = VqVae::new(&vs.root(), shape(), &common::tiny_model());
    let d = shape().token_dim() as i64;
    let tokens = Tensor::randn([32, 2, d], (Kind::Float, Device::Cpu));
    let terminal = Tensor::zeros([32, 2], (Kind::Float, Device::Cpu));
    let start = model.start_states(&tokens);
    let zq = model.codebook.lookup(&model.codes(&tokens, &terminal));
    let predicted = tch::no_grad(|| model.decode(&start, &zq, false).narrow(-1, 0, 1));
    move |shift, tau| {
        let moved = tokens.copy();
        tch::no_grad(|| moved.narrow(-1, 0, 1).copy_(&(&predicted + shift)));
        let cfg = VqLossConfig {
            return_expectile: tau,
            ..Default::default()
        };
        let l = tch::no_grad(|| model.decoder_losses(&start, &zq, &moved, &terminal, &cfg, false));
        (
            l.reconstruction.double_value(&[]),
            l.returns.double_value(&[]),
        )
    }
}

#[test]
fn an_upper_return_expectile_weighs_a_return_predicted_too_low_more_than_one_too_high() {
    let losses_with_return_error = return_error_losses();
    // At τ = 0.5 (the default, the paper's squared error) an error of +1 costs what −1 does.
    let (base5, _) = losses_with_return_error(0.0, 0.5);
    let (low5, low_window5) = losses_with_return_error(1.0, 0.5);
    let (high5, high_window5) = losses_with_return_error(-1.0, 0.5);
    assert!((low5 - high5).abs() < 1e-6 && (low_window5 - high_window5).abs() < 1e-6);
    assert!(low5 > base5 + 1e-3);
    // At τ = 0.9 the return's part of the loss is 0.9 against 0.1 of it: 9× for a prediction
    // below the data's return, in the token terms and in the window-mean term alike.
    let (base, _) = losses_with_return_error(0.0, 0.9);
    let (low, low_window) = losses_with_return_error(1.0, 0.9);
    let (high, high_window) = losses_with_return_error(-1.0, 0.9);
    let ratio = (low - base) / (high - base);
    assert!((ratio - 9.0).abs() < 1e-3, "token terms: {ratio}");
    assert!(
        (low_window / high_window - 9.0).abs() < 1e-3,
        "window term: {low_window} / {high_window}"
    );
    // ... and the whole return error at τ = 0.5 is the mean of the two (2τ + 2(1 − τ) = 2).
    assert!(((low - base) + (high - base) - 2.0 * (low5 - base5)).abs() < 1e-5);
}

#[test]
fn one_ema_update_on_a_tiny_codebook_matches_the_formula() {
    let vs = nn::VarStore::new(Device::Cpu);
    let mut cfg = common::tiny_model();
    cfg.codebook_size = 3;
    cfg.code_dim = 2;
    let mut model = VqVae::new(&vs.root(), shape(), &cfg);
    let cb = &mut model.codebook;
    tch::no_grad(|| {
        cb.embedding
            .copy_(&Tensor::from_slice(&[0.0f32, 0.0, 1.0, 1.0, 5.0, 5.0]).view([3, 2]));
        cb.ema_w.copy_(&cb.embedding);
        cb.ema_count.copy_(&Tensor::from_slice(&[1.0f32, 1.0, 1.0]));
    });
    // Two vectors assigned to code 0, one to code 2, none to code 1.
    let ze = Tensor::from_slice(&[0.2f32, 0.0, 0.4, 0.2, 6.0, 4.0]).view([3, 2]);
    let idx = Tensor::from_slice(&[0i64, 0, 2]);
    let loss = VqLossConfig {
        ema_decay: 0.9,
        ema_epsilon: 0.1,
        dead_code_threshold: 0.0,
        ..Default::default()
    };
    let restarted = cb.ema_update(&ze, &idx, &loss);
    assert_eq!(restarted, 0);

    let d = 0.9f64;
    let counts = [
        d * 1.0 + (1.0 - d) * 2.0,
        d * 1.0,
        d * 1.0 + (1.0 - d) * 1.0,
    ];
    let w = [
        [d * 0.0 + (1.0 - d) * 0.6, d * 0.0 + (1.0 - d) * 0.2],
        [d * 1.0, d * 1.0],
        [d * 5.0 + (1.0 - d) * 6.0, d * 5.0 + (1.0 - d) * 4.0],
    ];
    let total: f64 = counts.iter().sum();
    let got_count: Vec<f32> = Vec::try_from(&cb.ema_count).unwrap();
    let got_emb: Vec<f32> = Vec::try_from(cb.embedding.view([-1])).unwrap();
    for k in 0..3 {
        assert!((got_count[k] as f64 - counts[k]).abs() < 1e-6);
        let smoothed = (counts[k] + 0.1) / (total + 3.0 * 0.1) * total;
        for j in 0..2 {
            let want = w[k][j] / smoothed;
            assert!(
                (got_emb[k * 2 + j] as f64 - want).abs() < 1e-5,
                "code {k} dim {j}: {} vs {want}",
                got_emb[k * 2 + j]
            );
        }
    }
}

#[test]
fn a_dead_code_restarts_at_an_encoder_output() {
    let vs = nn::VarStore::new(Device::Cpu);
    let mut cfg = common::tiny_model();
    cfg.codebook_size = 2;
    cfg.code_dim = 2;
    let mut model = VqVae::new(&vs.root(), shape(), &cfg);
    let cb = &mut model.codebook;
    tch::no_grad(|| {
        cb.ema_count.copy_(&Tensor::from_slice(&[1.0f32, 1e-6]));
    });
    let ze = Tensor::from_slice(&[3.0f32, 4.0, 3.0, 4.0]).view([2, 2]);
    let idx = Tensor::from_slice(&[0i64, 0]);
    let loss = VqLossConfig {
        dead_code_threshold: 1e-3,
        ..Default::default()
    };
    assert_eq!(cb.ema_update(&ze, &idx, &loss), 1);
    let row: Vec<f32> = Vec::try_from(cb.embedding.get(1)).unwrap();
    assert_eq!(row, vec![3.0, 4.0]);
    assert!(cb.embedding.isfinite().all().int64_value(&[]) == 1);
}

/// Trains the tiny VQ-VAE and prior on the synthetic point-mass data.
fn train_tiny(dir: &std::path::Path, vq_steps: u64, prior_steps: u64) -> (TokenDataset, Manifest) {
    let raw = point_mass(6_000, 60, 7);
    let env = common::point_mass_env();
    let data = TokenDataset::new(&raw, &env).unwrap();
    let manifest = Manifest::new(
        env,
        data.shape,
        common::tiny_model(),
        VqLossConfig::default(),
        data.normalizer.clone(),
    );
    let cfg = TrainConfig {
        steps: vq_steps,
        batch_size: 128,
        learning_rate: 1e-3,
        seed: 3,
        checkpoint_every: 100,
        progress: false,
        ..Default::default()
    };
    train_vqvae(&data, "point-mass", "sha256:test", manifest, &cfg, dir).unwrap();
    let cfg = TrainConfig {
        steps: prior_steps,
        ..cfg
    };
    let manifest = train_prior(&data, "point-mass", "sha256:test", &cfg, dir).unwrap();
    (data, manifest)
}

#[test]
fn training_reduces_reconstruction_fivefold_and_the_prior_beats_the_code_marginal() {
    let dir = tempfile::tempdir().unwrap();
    tch::manual_seed(3);
    let raw = point_mass(6_000, 60, 7);
    let env = common::point_mass_env();
    let data = TokenDataset::new(&raw, &env).unwrap();
    let manifest = Manifest::new(
        env,
        data.shape,
        common::tiny_model(),
        VqLossConfig::default(),
        data.normalizer.clone(),
    );
    let eval: Vec<usize> = (0..data.len()).step_by(7).collect();
    let (_, mut fresh) = lmap_models::checkpoint::new_vqvae(&manifest, Device::Cpu);
    let before = eval_vqvae(&mut fresh, &data, &eval, &manifest.loss)["reconstruction"];

    let (data, manifest) = train_tiny(dir.path(), 600, 400);
    let ckpt = Checkpoint::load(dir.path(), Device::Cpu).unwrap();
    let mut vq = ckpt.vqvae;
    let after = eval_vqvae(&mut vq, &data, &eval, &manifest.loss)["reconstruction"];
    assert!(
        after * 5.0 < before,
        "reconstruction {before:.4} → {after:.4}: less than 5× lower after 600 steps"
    );

    let (codes, states) = encode_windows(&vq, &data);
    let ce = eval_prior(&ckpt.prior, &codes, &states);
    let marginal =
        lmap_models::train::marginal_cross_entropy(&codes, manifest.model.codebook_size as i64);
    assert!(
        ce < marginal - 0.1,
        "prior cross-entropy {ce:.4} vs code marginal {marginal:.4}"
    );
    let record = manifest.prior.unwrap();
    assert_eq!(record.steps, 400);
    assert!(record.final_losses.contains_key("cross_entropy"));
}

#[test]
fn a_checkpoint_round_trips_bit_exactly_and_training_resumes_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let (_, manifest) = train_tiny(dir.path(), 100, 100);
    let ckpt = Checkpoint::load(dir.path(), Device::Cpu).unwrap();
    let copy = tempfile::tempdir().unwrap();
    ckpt.save(copy.path()).unwrap();
    let again = Checkpoint::load(copy.path(), Device::Cpu).unwrap();
    assert_eq!(again.manifest, manifest);
    for (a, b) in [
        (&ckpt.vqvae_vs, &again.vqvae_vs),
        (&ckpt.prior_vs, &again.prior_vs),
    ] {
        let (va, vb) = (a.variables(), b.variables());
        assert_eq!(va.len(), vb.len());
        for (name, t) in va {
            assert!(t.equal(&vb[&name]), "{name} differs after the round trip");
        }
    }

    // Resuming to 150 steps continues from step 100 (the record's step count moves on).
    let raw = point_mass(6_000, 60, 7);
    let data = TokenDataset::new(&raw, &common::point_mass_env()).unwrap();
    let cfg = TrainConfig {
        steps: 150,
        batch_size: 128,
        learning_rate: 1e-3,
        seed: 3,
        checkpoint_every: 100,
        progress: false,
        ..Default::default()
    };
    let resumed = train_vqvae(
        &data,
        "point-mass",
        "sha256:test",
        manifest.clone(),
        &cfg,
        dir.path(),
    )
    .unwrap();
    assert_eq!(resumed.vqvae.unwrap().steps, 150);
}

#[test]
fn the_inference_api_returns_distributions_and_raw_unit_macros_and_names_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let (data, manifest) = train_tiny(dir.path(), 50, 50);
    let model =
        lmap_models::InferenceModel::new(Checkpoint::load(dir.path(), Device::Cpu).unwrap());
    let k = manifest.model.codebook_size;
    let (tokens, _) = data.batch(&[0, 10, 20]);
    let d = data.shape.token_dim();
    let states: Vec<f32> = (0..3)
        .flat_map(|i| tokens[i * 2 * d + 1..i * 2 * d + 5].to_vec())
        .collect();

    let p = model.code_probs(&states).unwrap();
    assert_eq!(p.len(), 3 * k);
    for row in p.chunks(k) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
    let q = model.outcome_probs(&states, &[0, 1, 2]).unwrap();
    assert_eq!(q.len(), 3 * k);

    let two = model.decode(&states, &[0, 1, 2], Some(&[3, 4, 5])).unwrap();
    assert_eq!(
        (
            two.r0.len(),
            two.s0.len(),
            two.macro0.len(),
            two.r1.len(),
            two.s1.len(),
            two.p_term.len()
        ),
        (3, 12, 18, 3, 12, 3)
    );
    let one = model.decode(&states, &[0, 1, 2], None).unwrap();
    assert!(one.r1.is_empty() && one.s1.is_empty());
    // Token 0 depends only on (s, z): the same with or without an outcome (causal decoder).
    for (a, b) in one.macro0.iter().zip(&two.macro0) {
        assert!((a - b).abs() < 1e-5);
    }
    // Macros are de-normalized: raw point-mass actions are about ±0.8, never the z-scored ±1.5.
    let n = &manifest.normalization;
    let raw_mean: f32 = n.act_mean.iter().sum::<f32>() / 2.0;
    let mean: f32 = two.macro0.iter().sum::<f32>() / two.macro0.len() as f32;
    assert!((mean - raw_mean).abs() < 1.0);

    let err = model
        .decode(&states, &[0, 1], None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("codes"), "{err}");
    let err = model.code_probs(&states[..5]).unwrap_err().to_string();
    assert!(err.contains("states"), "{err}");
    let err = model
        .outcome_probs(&states, &[0, 1, k as u32])
        .unwrap_err()
        .to_string();
    assert!(err.contains("codebook"), "{err}");
}

#[test]
fn one_packed_copy_of_the_weights_serves_several_threads_each_counting_its_own_work() {
    use lmap_models::measure::hopper_manifest;
    use lmap_models::{Inference, InferenceModel};
    let ckpt = Checkpoint::untrained(
        hopper_manifest(lmap_models::ModelConfig::cpu()),
        Device::Cpu,
    )
    .unwrap();
    let model = InferenceModel::new(ckpt);
    let states = vec![0.25f32; 3 * model.obs_dim()];
    let want = model.code_probs(&states).unwrap();
    // The checkpoint's tensors are freed: the packed weights stand alone.
    let model = model.into_inference();
    let packed = model.packed().clone();
    std::thread::scope(|s| {
        for _ in 0..2 {
            let (packed, states, want) = (packed.clone(), &states, &want);
            s.spawn(move || {
                let own = Inference::new(packed);
                assert_eq!(&own.code_probs(states).unwrap(), want);
                assert_eq!(own.counters().rows_requested, 3);
            });
        }
    });
    assert_eq!(model.counters().rows_requested, 3);
    assert!(std::sync::Arc::ptr_eq(model.packed(), &packed));
}

// bf16 inference against f32 (the f32 engine and the training graph): the largest absolute
// difference over the 300 rows below on the tiny checkpoint. Measured over six runs (x86-64 with
// AVX-512, MKL's bf16 products; the tiny training is not bit-reproducible run to run):
// probabilities 3.4e-4 to 6.0e-4, decoded outputs 1.5e-3 to 2.3e-3 (always s1; r0, r1 and p_term
// 3e-4 to 6e-4). The bounds leave a margin of 3 to 7× for other machines and BLAS kernels (AMX,
// AVX512-BF16 accumulate in another order): 2e-3 and 1e-2. A bf16 attention whose position 1
// ignores its prefix misses them by 4× and 11× (p(z'|z,s) 8.6e-3 to 1.7e-2, s1 0.11); the former
// bounds, 0.1 and 0.5, passed it.
const BF16_PROBS_TOL: f32 = 2e-3;
const BF16_DECODED_TOL: f32 = 1e-2;

/// States with repeats, codes with repeats: what a search's batches look like.
fn repeated_rows(o: usize, k: u32) -> (Vec<f32>, Vec<u32>, Vec<u32>) {
    let mut states = Vec::new();
    let mut codes = Vec::new();
    let mut outcomes = Vec::new();
    for i in 0..300usize {
        let s = i % 7;
        states.extend((0..o).map(|d| ((s * 31 + d * 7) % 11) as f32 / 5.0 - 1.0));
        codes.push(((i / 3) % 5) as u32 % k);
        outcomes.push(((i * 13) % 4) as u32 % k);
    }
    (states, codes, outcomes)
}

#[test]
fn shared_prefixes_and_merged_duplicates_compute_the_same_values_with_fewer_tokens() {
    use lmap_models::inference::{InferenceOptions, Precision};
    let dir = tempfile::tempdir().unwrap();
    train_tiny(dir.path(), 30, 30);
    let full = lmap_models::InferenceModel::with_options(
        Checkpoint::load(dir.path(), Device::Cpu).unwrap(),
        InferenceOptions::full_work(),
    );
    let fast = lmap_models::InferenceModel::with_options(
        Checkpoint::load(dir.path(), Device::Cpu).unwrap(),
        InferenceOptions::default(),
    );
    let bf16 = lmap_models::InferenceModel::with_options(
        Checkpoint::load(dir.path(), Device::Cpu).unwrap(),
        InferenceOptions {
            precision: Precision::Bf16,
            ..Default::default()
        },
    );
    let (states, codes, outcomes) = repeated_rows(4, 16);
    let close = |a: &[f32], b: &[f32], tol: f32, what: &str| {
        assert_eq!(a.len(), b.len(), "{what}");
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= tol, "{what}: max difference {worst} > {tol}");
    };
    for (model, tol, decoded_tol) in [
        (&fast, 1e-5, 5e-5),
        (&bf16, BF16_PROBS_TOL, BF16_DECODED_TOL),
    ] {
        close(
            &full.code_probs(&states).unwrap(),
            &model.code_probs(&states).unwrap(),
            tol,
            "code_probs",
        );
        close(
            &full.outcome_probs(&states, &codes).unwrap(),
            &model.outcome_probs(&states, &codes).unwrap(),
            tol,
            "outcome_probs",
        );
        let (a, b) = (
            full.decode(&states, &codes, Some(&outcomes)).unwrap(),
            model.decode(&states, &codes, Some(&outcomes)).unwrap(),
        );
        for (x, y, what) in [
            (&a.r0, &b.r0, "r0"),
            (&a.s1, &b.s1, "s1"),
            (&a.r1, &b.r1, "r1"),
            (&a.macro0, &b.macro0, "macro0"),
            (&a.p_term, &b.p_term, "p_term"),
        ] {
            close(x, y, decoded_tol, what);
        }
    }
    full.reset_counters();
    fast.reset_counters();
    for m in [&full, &fast] {
        m.outcome_probs(&states, &codes).unwrap();
        m.decode(&states, &codes, Some(&outcomes)).unwrap();
    }
    let (f, q) = (full.counters(), fast.counters());
    assert_eq!(f.rows_requested, q.rows_requested);
    // 300 rows: 7 distinct states, 7·5 distinct (s, z) prefixes, few distinct (s, z, z') rows.
    assert_eq!(f.decoder_tokens, 600);
    assert!(q.decoder_tokens * 3 < f.decoder_tokens, "{q:?} vs {f:?}");
    assert!(q.prior_tokens * 4 < f.prior_tokens, "{q:?} vs {f:?}");
}

#[test]
fn the_inference_engine_matches_the_training_graph() {
    use lmap_models::inference::{InferenceOptions, Precision};
    use tch::{Kind, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let (_, manifest) = train_tiny(dir.path(), 30, 30);
    let (o, k) = (manifest.shape.obs_dim, manifest.model.codebook_size);
    let (states, codes, outcomes) = repeated_rows(o, k as u32);
    let n = codes.len() as i64;
    let worst = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    let flat =
        |t: Tensor| Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().view([-1])).unwrap();
    for (options, tol, decoded_tol) in [
        (InferenceOptions::full_work(), 1e-4, 5e-4),
        (InferenceOptions::default(), 1e-4, 5e-4),
        (
            InferenceOptions {
                precision: Precision::Bf16,
                ..Default::default()
            },
            BF16_PROBS_TOL,
            BF16_DECODED_TOL,
        ),
    ] {
        let model = lmap_models::InferenceModel::with_options(
            Checkpoint::load(dir.path(), Device::Cpu).unwrap(),
            options,
        );
        let ck = &model.checkpoint;
        let s = Tensor::from_slice(&states).view([n, o as i64]);
        let z = Tensor::from_slice(&codes.iter().map(|&c| c as i64).collect::<Vec<_>>());
        let z1 = Tensor::from_slice(&outcomes.iter().map(|&c| c as i64).collect::<Vec<_>>());
        let (p0, p1, dec) = tch::no_grad(|| {
            let logits = ck.prior.logits(Some(&z.view([n, 1])), &s, false);
            let dec = ck.vqvae.decode_codes(&s, &Tensor::stack(&[&z, &z1], 1));
            (
                flat(logits.select(1, 0).softmax(-1, Kind::Float)),
                flat(logits.select(1, 1).softmax(-1, Kind::Float)),
                dec,
            )
        });
        let what = format!("{options:?}");
        let w = worst(&model.code_probs(&states).unwrap(), &p0);
        assert!(w <= tol, "p(z|s) {what}: max difference {w} > {tol}");
        let w = worst(&model.outcome_probs(&states, &codes).unwrap(), &p1);
        assert!(w <= tol, "p(z'|z,s) {what}: max difference {w} > {tol}");
        let d = model.decode(&states, &codes, Some(&outcomes)).unwrap();
        let m = manifest.shape.macro_dim() as i64;
        let token = |t: i64| dec.select(1, t);
        let norm = &manifest.normalization;
        for (got, want, name) in [
            (d.r0.clone(), flat(token(0).select(-1, 0)), "r0"),
            (d.s0.clone(), flat(token(0).narrow(-1, 1, o as i64)), "s0"),
            (
                d.macro0.clone(),
                norm.denormalize_actions(&flat(token(0).narrow(-1, 1 + o as i64, m))),
                "macro0",
            ),
            (d.r1.clone(), flat(token(1).select(-1, 0)), "r1"),
            (d.s1.clone(), flat(token(1).narrow(-1, 1, o as i64)), "s1"),
            (
                d.p_term.clone(),
                flat(token(1).select(-1, 1 + o as i64 + m)),
                "p_term",
            ),
        ] {
            let w = worst(&got, &want);
            assert!(
                w <= decoded_tol,
                "{name} {what}: max difference {w} > {decoded_tol}"
            );
        }
    }
}

#[test]
fn precision_resolution_builds_the_chosen_precision_and_measurement_leaves_the_model_as_it_was() {
    use lmap_models::inference::{InferenceOptions, Precision};
    use lmap_models::measure::hopper_manifest;
    use lmap_models::precision::{measure, resolve, CpuBf16, PrecisionSetting};
    let untrained = || {
        Checkpoint::untrained(
            hopper_manifest(lmap_models::ModelConfig::cpu()),
            Device::Cpu,
        )
    };
    let none = CpuBf16::default();
    // No native bf16: auto is f32 without measuring; an explicit bf16 is obeyed with a warning.
    let (model, r) = resolve(
        PrecisionSetting::Auto,
        none,
        untrained().unwrap(),
        InferenceOptions::default(),
    )
    .unwrap();
    assert_eq!(
        (model.options().precision, r.precision),
        (Precision::F32, Precision::F32)
    );
    assert!(r.timings.is_none());
    let (mut model, r) = resolve(
        PrecisionSetting::Fixed(Precision::Bf16),
        none,
        untrained().unwrap(),
        InferenceOptions {
            chunk_rows: 64,
            ..InferenceOptions::default()
        },
    )
    .unwrap();
    assert_eq!(model.options().precision, Precision::Bf16);
    assert_eq!(model.options().chunk_rows, 64);
    assert!(r.warning.is_some());
    // The measurement runs both precisions and puts the model back, counters included.
    let states = vec![0.25f32; 2 * model.obs_dim()];
    let before = model.code_probs(&states).unwrap();
    let counters = model.counters();
    let t = measure(&mut model).unwrap();
    assert!(t.f32_ms.is_finite() && t.f32_ms > 0.0, "{t:?}");
    assert!(t.bf16_ms.is_finite() && t.bf16_ms > 0.0, "{t:?}");
    assert_eq!(model.options().precision, Precision::Bf16);
    assert_eq!(model.counters(), counters);
    assert_eq!(model.code_probs(&states).unwrap(), before);
    // Auto on a CPU reported as native measures and takes one of the two.
    let amx = CpuBf16 {
        amx_bf16: true,
        avx512_bf16: false,
    };
    let (model, r) = resolve(
        PrecisionSetting::Auto,
        amx,
        untrained().unwrap(),
        InferenceOptions::default(),
    )
    .unwrap();
    assert!(r.timings.is_some(), "{r:?}");
    assert_eq!(model.options().precision, r.precision);
    assert!(r.reason.contains("ms vs"), "{}", r.reason);
}
