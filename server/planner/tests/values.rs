//! How a path's value is backed up (`value_backup`), on fake worlds whose decoded returns are
//! consistent returns-to-go (R̂0 = the macro's rewards + γ^L·R̂1): counting only the leaf's
//! return-to-go prefers the path that earns later; counting the rewards along the path does not.

use lmap_planner::fake::{uniform, FakeDecode, FakeWorld, WorldEvaluator};
use lmap_planner::{decide, EpisodeSearch, ManualClock, ModelSpec, PlannerConfig, ValueBackup};

const SPEC: ModelSpec = ModelSpec {
    obs_dim: 1,
    act_dim: 1,
    macro_len: 3,
    codebook_size: 2,
};

/// γ^L at the default tree discount (0.99, L = 3).
fn disc() -> f32 {
    0.99f32.powi(3)
}

/// A holder of one unit of money (state 1) can convert it now (code 0: reward 1.0, then nothing
/// is left, state 0) or wait (code 1: reward 0, still holding). The data's continuation from a
/// holding state is worth 0.8 (it converts later at a worse rate), so waiting's return-to-go is
/// γ^L·0.8. Converting now is best (1.0 against at most γ^L·1.0 for waiting once).
struct Liquidation;

impl FakeWorld for Liquidation {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        uniform(2)
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        uniform(2)
    }
    fn decode(&self, s: &[f32], z: u32, _zp: Option<u32>) -> FakeDecode {
        let holding = s[0] > 0.5;
        // (R̂0, next state, R̂1)
        let (r0, next, r1) = match (holding, z) {
            (true, 0) => (1.0, 0.0, 0.0),
            (true, _) => (disc() * 0.8, 1.0, 0.8),
            (false, _) => (0.0, 0.0, 0.0),
        };
        FakeDecode {
            r0,
            s0: s.to_vec(),
            macro0: vec![z as f32; 3],
            r1,
            s1: vec![next],
            p_term: 0.0,
        }
    }
}

/// Code 0 ends the episode with reward 0.5 (p_term = `end_p_term`); code 1 earns 0.6 and goes on
/// to a state where nothing more is earned. Past the end (state 2), the decoder, never trained
/// there, promises 2.0 for every code.
struct TerminalPromise {
    end_p_term: f32,
}

impl FakeWorld for TerminalPromise {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        uniform(2)
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        uniform(2)
    }
    fn decode(&self, s: &[f32], z: u32, _zp: Option<u32>) -> FakeDecode {
        // (R̂0, next state, R̂1, p_term)
        let (r0, next, r1, p_term) = if s[0] > 1.5 {
            (2.0, 2.0, 2.0, 0.0)
        } else if s[0] > 0.5 {
            (0.0, 1.0, 0.0, 0.0)
        } else if z == 0 {
            (0.5, 2.0, 0.0, self.end_p_term)
        } else {
            (0.6, 1.0, 0.0, 0.0)
        };
        FakeDecode {
            r0,
            s0: s.to_vec(),
            macro0: vec![z as f32; 3],
            r1,
            s1: vec![next],
            p_term,
        }
    }
}

/// The first action (= the code chosen) and its expected return, from `obs`.
fn choose(world: impl FakeWorld, obs: f32, value_backup: ValueBackup) -> (f32, f32) {
    let config = PlannerConfig {
        root_candidates: 2,
        root_keep_ratio: 1.0,
        codes_per_state: 2,
        keep_ratio: 1.0,
        outcome_samples: 2,
        depth: 3,
        iterations: 50,
        value_backup,
        ..PlannerConfig::default()
    };
    let mut s = EpisodeSearch::with_clock(SPEC, config, 0, Box::new(ManualClock::new())).unwrap();
    let d = decide(
        &mut WorldEvaluator::new(world),
        &mut s,
        &[obs],
        None,
        None,
        0,
    )
    .unwrap();
    (d.action[0], d.expected_return)
}

#[test]
fn leaf_returns_wait_where_converting_now_is_best() {
    let (action, _) = choose(Liquidation, 1.0, ValueBackup::LeafReturns);
    assert_eq!(
        action, 1.0,
        "the leaf's return-to-go omits the reward of converting now"
    );
}

#[test]
fn path_rewards_convert_now_and_value_it_at_its_return() {
    let (action, q) = choose(Liquidation, 1.0, ValueBackup::PathRewards);
    assert_eq!(action, 0.0, "converting now earns 1.0");
    // Nothing is earned after converting: the backups leave its return-to-go as it is.
    assert!((q - 1.0).abs() < 1e-4, "{q}");
}

#[test]
fn path_rewards_count_nothing_past_a_predicted_terminal() {
    let (action, q) = choose(
        TerminalPromise { end_p_term: 1.0 },
        0.0,
        ValueBackup::PathRewards,
    );
    assert_eq!(action, 1.0, "0.6 now beats ending the episode with 0.5");
    assert!((q - 0.6).abs() < 1e-4, "{q}");
    // The world without its terminal flag: the promise past the end is believed.
    let (action, _) = choose(
        TerminalPromise { end_p_term: 0.0 },
        0.0,
        ValueBackup::PathRewards,
    );
    assert_eq!(action, 0.0);
}
