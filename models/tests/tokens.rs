//! Tokens, returns-to-go, time-outs and normalization against hand-computed values.

use lmap_models::config::EnvConfig;
use lmap_models::dataset::{returns_to_go, RawDataset, TokenDataset, STD_EPSILON};

fn env() -> EnvConfig {
    EnvConfig {
        env_id: "test".into(),
        macro_len: 2,
        tokens_per_window: 2,
        discount: 0.5,
        termination_penalty: Some(-10.0),
        max_path_length: 10,
    }
}

/// Trajectory A: 3 steps ending in a true terminal; trajectory B: 4 steps ending in a time-out.
fn data() -> RawDataset {
    RawDataset {
        obs_dim: 1,
        act_dim: 1,
        observations: vec![0.0, 1.0, 2.0, 10.0, 11.0, 12.0, 13.0],
        actions: vec![0.5, -0.5, 1.5, 2.0, 2.0, 2.0, 2.0],
        rewards: vec![1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0],
        terminals: vec![false, false, true, false, false, false, false],
        timeouts: vec![false, false, false, false, false, false, true],
    }
}

#[test]
fn returns_to_go_include_the_current_reward_replace_the_terminal_one_and_stop_at_time_outs() {
    let rtg = returns_to_go(&data(), &env());
    // A: the terminal reward 3 is replaced by the penalty −10.
    // R2 = −10, R1 = 2 + 0.5·(−10) = −3, R0 = 1 + 0.5·(−3) = −0.5.
    // B: no bootstrap after the time-out. R6 = 1, R5 = 1.5, R4 = 1.75, R3 = 1.875.
    assert_eq!(rtg, vec![-0.5, -3.0, -10.0, 1.875, 1.75, 1.5, 1.0]);
}

#[test]
fn without_a_penalty_the_terminal_reward_is_kept() {
    let mut e = env();
    e.termination_penalty = None;
    let rtg = returns_to_go(&data(), &e);
    assert_eq!(
        &rtg[..3],
        &[1.0 + 0.5 * (2.0 + 0.5 * 3.0), 2.0 + 0.5 * 3.0, 3.0]
    );
}

#[test]
fn synthesized_time_outs_restart_after_every_boundary() {
    let terminals = [false, false, false, false, false, true, false, false, false];
    let t = RawDataset::synthesize_timeouts(&terminals, 2);
    assert_eq!(
        t,
        vec![false, true, false, true, false, false, false, true, false]
    );
}

#[test]
fn windows_are_tokens_of_return_state_and_macro_with_padding_past_the_end() {
    let d = data();
    let tokens = TokenDataset::new(&d, &env()).unwrap();
    assert_eq!(tokens.len(), 7, "one window per real step");
    let n = &tokens.normalizer;
    // Population statistics plus epsilon.
    let obs: Vec<f64> = d.observations.iter().map(|&x| x as f64).collect();
    let mean = obs.iter().sum::<f64>() / 7.0;
    let std =
        (obs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 7.0).sqrt() as f32 + STD_EPSILON;
    assert!((n.obs_mean[0] - mean as f32).abs() < 1e-5);
    assert!((n.obs_std[0] - std).abs() < 1e-5);

    let rtg = returns_to_go(&d, &env());
    let r = |i: usize| (rtg[i] - n.return_mean) / n.return_std;
    let s = |i: usize| (d.observations[i] - n.obs_mean[0]) / n.obs_std[0];
    let a = |i: usize| (d.actions[i] - n.act_mean[0]) / n.act_std[0];
    let close = |got: &[f32], want: &[f32]| {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "got {got:?}, want {want:?}");
        }
    };

    // Window at step 0 of A: token 0 = [R0, s0, a0, a1]; token 1 starts at step 2, whose second
    // action lies past the end and is the mean (0 normalized); it is not padding.
    let (tok, term) = tokens.batch(&[0]);
    close(&tok, &[r(0), s(0), a(0), a(1), r(2), s(2), a(2), 0.0]);
    assert_eq!(term, vec![0.0, 0.0]);

    // Window at step 1 of A: token 1 would start at step 3, past the end: padding.
    let (tok, term) = tokens.batch(&[1]);
    close(&tok, &[r(1), s(1), a(1), a(2), 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(term, vec![0.0, 1.0]);

    // Window at step 0 of B (dataset step 3) never crosses into A or beyond B.
    let (tok, term) = tokens.batch(&[3, 5]);
    close(&tok[..8], &[r(3), s(3), a(3), a(4), r(5), s(5), a(5), a(6)]);
    close(&tok[8..], &[r(5), s(5), a(5), a(6), 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(term, vec![0.0, 0.0, 0.0, 1.0]);
}

#[test]
fn a_trajectory_longer_than_max_path_length_is_refused_by_name() {
    let mut e = env();
    e.max_path_length = 3;
    let err = TokenDataset::new(&data(), &e).unwrap_err().to_string();
    assert!(err.contains("max_path_length"), "{err}");
}

#[test]
fn a_constant_dimension_normalizes_to_zero_not_nan() {
    let mut d = data();
    d.observations = vec![4.0; 7];
    let tokens = TokenDataset::new(&d, &env()).unwrap();
    let (tok, _) = tokens.batch(&[0]);
    assert!(tok.iter().all(|v| v.is_finite()));
    assert_eq!(tok[1], 0.0);
}

#[test]
fn successors_are_the_step_after_each_macro_and_bootstrapped_targets_replace_its_return() {
    // macro_len 2, 2 tokens: trajectory A is steps 0..3 of the file, B steps 3..7.
    let (raw, e) = (data(), env());
    let d = TokenDataset::new(&raw, &e).unwrap();
    let n = &d.normalizer;
    let rtg = returns_to_go(&raw, &e);
    let ret = |i: usize| (rtg[i] - n.return_mean) / n.return_std;
    let obs = |i: usize| n.normalize_obs(&raw.observations[i..i + 1])[0];
    let windows = [0, 1, 3, 4];
    let (states, returns, live) = d.successors(&windows);
    // Window 0: token 0 is followed by A's step 2; token 1 (step 2) ends A inside its macro.
    // Window 1: token 0 (step 1) ends A inside its macro; token 1 is padding.
    // Windows 3 and 4 (B's steps 0 and 1): token 0 is followed by B's steps 2 and 3; B's
    // time-out ends token 1 inside its macro.
    assert_eq!(live, vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
    assert_eq!(
        states,
        vec![obs(2), 0.0, 0.0, 0.0, obs(5), 0.0, obs(6), 0.0]
    );
    assert_eq!(
        returns,
        vec![ret(2), 0.0, 0.0, 0.0, ret(5), 0.0, ret(6), 0.0]
    );

    // With a constant value V = 3 (normalized), a followed token's target is
    // R_b + γ^L·(3 − R_c); the others keep their return, and no other column changes.
    let (tokens, _) = d.batch(&windows);
    let dim = d.shape.token_dim() as i64;
    let t = tch::Tensor::from_slice(&tokens).view([4, 2, dim]);
    let value = tch::nn::func(|s| s.narrow(-1, 0, 1).zeros_like() + 3.0);
    let y = lmap_models::fitted_returns::bootstrapped_targets(&d, &windows, &t, &value, 0.25);
    let got = Vec::<f32>::try_from(y.select(-1, 0).reshape([-1])).unwrap();
    let gl = 0.25f32;
    let want = [
        ret(0) + gl * (3.0 - ret(2)),
        ret(2),
        ret(1),
        0.0,
        ret(3) + gl * (3.0 - ret(5)),
        ret(5),
        ret(4) + gl * (3.0 - ret(6)),
        ret(6),
    ];
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() < 1e-6, "token {i}: {g} vs {w}");
    }
    assert!(y.narrow(-1, 1, dim - 1).equal(&t.narrow(-1, 1, dim - 1)));
}
