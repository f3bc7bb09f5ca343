//! Behaviour of the planner on fake models whose answers are known: expectation vs best case,
//! the exact differences of `compat = official`, the no-search ablation, pUCT, the anytime
//! budget, warm re-rooting and reproducibility.

use std::time::Duration;

use lmap_planner::fake::{uniform, FakeDecode, FakeWorld, RandomWorld, WorldEvaluator};
use lmap_planner::{
    decide, plan, ChanceSnapshot, Clock, Compat, DecisionSnapshot, EpisodeSearch, Evaluator,
    ManualClock, ModelRequest, ModelResponse, ModelSpec, PlannerConfig, PlannerError, PlannerMode,
    Poll, RequestKind, Selection, TreeSnapshot,
};

const GAMMA: f64 = 0.99;

fn spec(k: usize) -> ModelSpec {
    ModelSpec {
        obs_dim: 1,
        act_dim: 1,
        macro_len: 3,
        codebook_size: k,
    }
}

/// Root state 0. Code 0 ("safe") always leads to state 1 (value 5); code 1 ("risky") leads to
/// state 2 (value 20) with probability 0.1 and to state 3 (value 0) otherwise; codes 2, 3 lead to
/// state 4 (value 1). States 1..4 are absorbing. r0 = value of the current state, r1 = value of
/// the next state. Expected next value: safe 5, risky 2; best case: risky 20.
struct SafeVsRisky;

fn value(s: f32) -> f32 {
    match s as i32 {
        1 => 5.0,
        2 => 20.0,
        4 => 1.0,
        _ => 0.0,
    }
}

impl FakeWorld for SafeVsRisky {
    fn spec(&self) -> ModelSpec {
        spec(4)
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        uniform(4)
    }
    fn outcome_probs(&self, s: &[f32], z: u32) -> Vec<f32> {
        if s[0] == 0.0 && z == 1 {
            vec![0.1, 0.9, 0.0, 0.0]
        } else {
            vec![1.0, 0.0, 0.0, 0.0]
        }
    }
    fn decode(&self, s: &[f32], z: u32, zp: Option<u32>) -> FakeDecode {
        let next = if s[0] != 0.0 {
            s[0]
        } else {
            match (z, zp.unwrap_or(0)) {
                (0, _) => 1.0,
                (1, 0) => 2.0,
                (1, _) => 3.0,
                _ => 4.0,
            }
        };
        FakeDecode {
            r0: value(s[0]),
            s0: s.to_vec(),
            macro0: vec![z as f32, z as f32 + 0.1, z as f32 + 0.2],
            r1: value(next),
            s1: vec![next],
            p_term: 0.0,
        }
    }
}

fn run<W: FakeWorld>(
    world: W,
    config: PlannerConfig,
    seed: u64,
    obs: &[f32],
    cap: u32,
) -> (lmap_planner::Decision, TreeSnapshot, WorldEvaluator<W>) {
    let mut ev = WorldEvaluator::new(world);
    let spec = ev.spec();
    let mut s =
        EpisodeSearch::with_clock(spec, config, seed, Box::new(ManualClock::new())).unwrap();
    let d = decide(&mut ev, &mut s, obs, None, Some(cap), 0).unwrap();
    let snap = s.snapshot().unwrap();
    (d, snap, ev)
}

fn root_chance(snap: &TreeSnapshot, code: u32) -> &ChanceSnapshot {
    snap.root.chances.iter().find(|c| c.code == code).unwrap()
}

fn all_decisions(d: &DecisionSnapshot) -> Vec<&DecisionSnapshot> {
    let mut v = vec![d];
    for c in &d.chances {
        for x in &c.children {
            v.extend(all_decisions(x));
        }
    }
    v
}

#[test]
fn picks_the_best_expected_return_not_the_best_case() {
    for compat in [Compat::Lmap, Compat::Official] {
        for seed in 0..5 {
            let config = PlannerConfig {
                compat,
                root_candidates: 4,
                outcome_samples: 64,
                depth: 2,
                ..PlannerConfig::default()
            };
            let (d, snap, _) = run(SafeVsRisky, config, seed, &[0.0], 100);
            // The trap is real: the risky code's sampled outcomes include the best case (its
            // two outcome states, values 20 and 0, were both sampled).
            let risky = root_chance(&snap, 1);
            assert_eq!(risky.initial_distinct, 2, "seed {seed}");
            let safe = root_chance(&snap, 0);
            assert_eq!(d.code, 0, "{compat:?} seed {seed}: picked {} ", d.code);
            assert_eq!(d.action, vec![0.0]);
            assert_eq!(d.macro_actions, vec![0.0, 0.1, 0.2]);
            assert!(safe.visits > risky.visits);
            assert!(safe.q > risky.q);
            assert!((d.expected_return as f64 - safe.q).abs() < 1e-5);
        }
    }
}

/// r0(z) = z, r1(z) = 10 + z, next state = z + 1 (deterministic), absorbing below the root.
struct Deterministic {
    k: usize,
}

impl FakeWorld for Deterministic {
    fn spec(&self) -> ModelSpec {
        spec(self.k)
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        uniform(self.k)
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        uniform(self.k)
    }
    fn decode(&self, s: &[f32], z: u32, _zp: Option<u32>) -> FakeDecode {
        let next = if s[0] == 0.0 { z as f32 + 1.0 } else { s[0] };
        FakeDecode {
            r0: z as f32,
            s0: vec![s[0] + 1e-3],
            macro0: vec![z as f32; 3],
            r1: 10.0 + z as f32,
            s1: vec![next],
            p_term: 0.0,
        }
    }
}

#[test]
fn official_discounts_cached_outcome_returns_twice() {
    let n = 4.0;
    for compat in [Compat::Lmap, Compat::Official] {
        let config = PlannerConfig {
            compat,
            root_candidates: 4,
            root_keep_ratio: 1.0,
            ..PlannerConfig::default()
        };
        let (_, snap, _) = run(Deterministic { k: 4 }, config, 1, &[0.0], 1);
        assert_eq!(snap.root.chances.len(), 4);
        let g = match compat {
            Compat::Lmap => GAMMA.powi(3),
            Compat::Official => GAMMA.powi(6),
        };
        for c in &snap.root.chances {
            let z = c.code as f64;
            let want = (z + g * n * (10.0 + z)) / (n + 1.0);
            assert!(
                (c.q - want).abs() < 1e-4,
                "{compat:?} code {z}: q {} want {want}",
                c.q
            );
        }
    }
}

#[test]
fn visit_counts_grow_by_kept_times_n_plus_one_under_official() {
    for compat in [Compat::Lmap, Compat::Official] {
        let config = PlannerConfig {
            compat,
            root_candidates: 4,
            widening: false,
            depth: 2,
            ..PlannerConfig::default()
        };
        // Iteration 1 expands the root, iteration 2 expands one depth-1 leaf (2 kept codes).
        let (_, snap, _) = run(Deterministic { k: 4 }, config, 3, &[0.0], 2);
        let mut visits: Vec<f64> = snap.root.chances.iter().map(|c| c.visits).collect();
        visits.sort_by(f64::total_cmp);
        match compat {
            Compat::Lmap => assert_eq!(visits, vec![1.0, 2.0]),
            Compat::Official => assert_eq!(visits, vec![5.0, 5.0 + 2.0 * 5.0]),
        }
        let leaf = snap
            .root
            .chances
            .iter()
            .flat_map(|c| &c.children)
            .find(|d| d.expanded)
            .unwrap();
        let create: Vec<f64> = leaf.chances.iter().map(|c| c.visits).collect();
        match compat {
            Compat::Lmap => assert_eq!(create, vec![1.0, 1.0]),
            Compat::Official => assert_eq!(create, vec![5.0, 5.0]),
        }
    }
}

#[test]
fn lmap_widens_on_its_own_children_where_official_counts_siblings() {
    // Eight kept root codes, each with a single (deterministic) outcome state: |C| = 1 < N^0.1
    // once N ≥ 2, but 8 siblings < N^0.1 never holds.
    let mut widenings = Vec::new();
    for compat in [Compat::Lmap, Compat::Official] {
        let config = PlannerConfig {
            compat,
            root_candidates: 8,
            root_keep_ratio: 1.0,
            depth: 2,
            ..PlannerConfig::default()
        };
        let (d, snap, _) = run(Deterministic { k: 8 }, config, 4, &[0.0], 40);
        let pw: u32 = snap.root.chances.iter().map(|c| c.widenings).sum();
        assert_eq!(pw, d.stats.widenings);
        widenings.push(pw);
    }
    assert!(widenings[0] > 0, "lmap should widen: {widenings:?}");
    assert_eq!(widenings[1], 0, "official cannot widen with 8 siblings");
}

/// Root state 0: 2 codes; outcomes uniform over K codes, next state = 1 + z' (distinct).
struct ManyOutcomes {
    k: usize,
}

impl FakeWorld for ManyOutcomes {
    fn spec(&self) -> ModelSpec {
        spec(self.k)
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        uniform(self.k)
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        uniform(self.k)
    }
    fn decode(&self, s: &[f32], z: u32, zp: Option<u32>) -> FakeDecode {
        let zp = zp.unwrap_or(0);
        FakeDecode {
            r0: 0.1 * z as f32,
            s0: vec![s[0] + 1e-3],
            macro0: vec![z as f32; 3],
            r1: 0.01 * zp as f32,
            s1: vec![s[0] + 1000.0 * (1.0 + zp as f32) + 10.0 * z as f32],
            p_term: 0.0,
        }
    }
}

#[test]
fn official_widens_with_one_sibling_taking_token_zero_and_expanding_b_mu_codes() {
    // One kept root code (M = 2, λ = 0.5) with several distinct outcomes: official fires
    // (1 sibling < N^0.1) and adds the token-0 state ≈ s; lmap (|C| ≥ 2) does not.
    let mk = |compat| PlannerConfig {
        compat,
        root_candidates: 2,
        depth: 2,
        ..PlannerConfig::default()
    };
    let (_, lmap, _) = run(ManyOutcomes { k: 4 }, mk(Compat::Lmap), 5, &[0.0], 20);
    let (_, off, ev) = run(ManyOutcomes { k: 4 }, mk(Compat::Official), 5, &[0.0], 20);
    assert_eq!(lmap.root.chances.len(), 1);
    assert!(
        lmap.root.chances[0].initial_distinct >= 2,
        "precondition: distinct outcomes"
    );
    assert_eq!(lmap.root.chances[0].widenings, 0);
    let c = &off.root.chances[0];
    assert!(c.widenings > 0);
    // The widened child sits at the token-0 state of the decode from the root (s + 1e-3).
    let widened = c
        .children
        .iter()
        .find(|d| d.state == vec![1e-3])
        .expect("token-0 child");
    // Online expansion under official: max(1, ⌊B·μ⌋) = 2 codes, all kept.
    assert!(widened.expanded);
    assert_eq!(widened.chances.len(), 2);
    // The widened outcome is not added to the pickable outcomes (as coded).
    assert_eq!(c.outcomes, 4);
    let online_outcome_rows: Vec<usize> = ev
        .calls
        .iter()
        .skip(6) // two pre-construction levels
        .filter(|(k, _)| *k == RequestKind::OutcomeProbs)
        .map(|(_, r)| *r)
        .collect();
    assert!(online_outcome_rows.contains(&2), "{online_outcome_rows:?}");
    assert!(!online_outcome_rows.iter().any(|&r| r > 2));
}

#[test]
fn lmap_widening_takes_the_next_state_and_expands_b_codes() {
    let config = PlannerConfig {
        root_candidates: 2,
        depth: 2,
        widening_alpha: 1.0,
        ..PlannerConfig::default()
    };
    let (d, snap, _) = run(ManyOutcomes { k: 64 }, config, 6, &[0.0], 20);
    assert!(d.stats.widenings > 0);
    assert!(d.stats.online_expansions > 0);
    let c = &snap.root.chances[0];
    assert_eq!(c.outcomes, 4 + c.widenings);
    for child in &c.children {
        // Every child is a token-1 state (≥ 1000), never the token-0 state ≈ s.
        assert!(child.state[0] >= 1000.0, "{:?}", child.state);
    }
    // Online expansion samples B = 4 codes and keeps them all (cached deep levels keep 2).
    let online = all_decisions(&snap.root)
        .into_iter()
        .filter(|d| d.chances.len() == 4)
        .count();
    assert!(online > 0);
    assert!(all_decisions(&snap.root)
        .iter()
        .all(|d| d.chances.len() <= 4));
}

#[test]
fn parallel_expansion_off_expands_one_code() {
    let config = PlannerConfig {
        root_candidates: 2,
        depth: 2,
        widening_alpha: 1.0,
        parallel_expansion: false,
        ..PlannerConfig::default()
    };
    let (d, snap, _) = run(ManyOutcomes { k: 64 }, config, 6, &[0.0], 20);
    assert!(d.stats.online_expansions > 0);
    let online: Vec<usize> = snap.root.chances[0]
        .children
        .iter()
        .filter(|x| x.expanded)
        .map(|x| x.chances.len())
        .collect();
    assert!(online.contains(&1), "{online:?}");
}

/// p(z|s): code 2 most likely; macros encode the code.
struct Peaked;

impl FakeWorld for Peaked {
    fn spec(&self) -> ModelSpec {
        spec(4)
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        vec![0.2, 0.1, 0.6, 0.1]
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        uniform(4)
    }
    fn decode(&self, s: &[f32], z: u32, _zp: Option<u32>) -> FakeDecode {
        FakeDecode {
            r0: 3.0 + z as f32,
            s0: s.to_vec(),
            macro0: vec![z as f32 / 10.0, 0.5, 0.7],
            r1: 0.0,
            s1: s.to_vec(),
            p_term: 0.0,
        }
    }
}

#[test]
fn no_search_mode_returns_the_prior_argmax_first_action() {
    let config = PlannerConfig {
        mode: PlannerMode::PriorArgmax,
        root_candidates: 4,
        ..PlannerConfig::default()
    };
    let mut ev = WorldEvaluator::new(Peaked);
    let mut s = EpisodeSearch::new(spec(4), config, 0).unwrap();
    let d = decide(&mut ev, &mut s, &[0.3], None, None, 0).unwrap();
    assert_eq!(d.code, 2);
    assert_eq!(d.action, vec![0.2]);
    assert_eq!(d.macro_actions, vec![0.2, 0.5, 0.7]);
    assert_eq!(d.expected_return, 5.0);
    assert_eq!(
        ev.calls,
        vec![(RequestKind::CodeProbs, 1), (RequestKind::DecodeOne, 1)]
    );
    assert!(s.snapshot().is_none());
}

/// Two codes with equal values everywhere; the prior favours code 0 (0.9).
struct EqualValues;

impl FakeWorld for EqualValues {
    fn spec(&self) -> ModelSpec {
        spec(2)
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        vec![0.9, 0.1]
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        vec![1.0, 0.0]
    }
    fn decode(&self, s: &[f32], z: u32, _zp: Option<u32>) -> FakeDecode {
        let next = if s[0] == 0.0 { 1.0 + z as f32 } else { s[0] };
        FakeDecode {
            r0: 1.0,
            s0: s.to_vec(),
            macro0: vec![z as f32; 3],
            r1: 1.0,
            s1: vec![next],
            p_term: 0.0,
        }
    }
}

#[test]
fn puct_follows_the_prior_where_uct_does_not() {
    let mk = |selection| PlannerConfig {
        selection,
        root_candidates: 2,
        root_keep_ratio: 1.0,
        codes_per_state: 2,
        depth: 3,
        widening: false,
        ..PlannerConfig::default()
    };
    let (_, uct, _) = run(EqualValues, mk(Selection::Uct), 7, &[0.0], 100);
    let (_, puct, _) = run(EqualValues, mk(Selection::Puct), 7, &[0.0], 100);
    let v = |s: &TreeSnapshot, z| root_chance(s, z).visits;
    assert!(
        (v(&uct, 0) - v(&uct, 1)).abs() <= 0.2 * v(&uct, 0),
        "uct {} {}",
        v(&uct, 0),
        v(&uct, 1)
    );
    assert!(
        v(&puct, 0) > 2.0 * v(&puct, 1),
        "puct {} {}",
        v(&puct, 0),
        v(&puct, 1)
    );
}

fn small_random() -> (RandomWorld, PlannerConfig) {
    let spec = ModelSpec {
        obs_dim: 3,
        act_dim: 2,
        macro_len: 3,
        codebook_size: 16,
    };
    let config = PlannerConfig {
        widening_alpha: 0.6,
        ..PlannerConfig::default()
    };
    (RandomWorld::new(spec, 11), config)
}

/// Drives a search with a clock that advances 1 ms per 64 model rows (at least 1 ms per call).
fn drive_timed(
    ev: &mut WorldEvaluator<RandomWorld>,
    s: &mut EpisodeSearch,
    clock: &ManualClock,
) -> lmap_planner::Decision {
    let obs_dim = ev.spec().obs_dim;
    let mut resp = None;
    loop {
        match s.poll(resp.take()).unwrap() {
            Poll::NeedModel(req) => {
                let rows = req.rows(obs_dim) as u64;
                clock.advance(Duration::from_micros(1000 * rows.div_ceil(64).max(1)));
                resp = Some(ev.evaluate(&req).unwrap());
            }
            Poll::Done(d) => return d,
        }
    }
}

#[test]
fn a_level_that_does_not_fit_is_expanded_online_at_full_depth() {
    let (world, config) = small_random();
    let clock = ManualClock::new();
    let mut ev = WorldEvaluator::new(world);
    let mut s = EpisodeSearch::with_clock(ev.spec(), config, 1, Box::new(clock.clone())).unwrap();
    let obs = [0.0, 0.25, -0.5];
    // Level 0 (64 rows) takes ~3 ms of model time; level 1 (~512 rows) is estimated at ~24 ms,
    // past the 10 ms deadline: the leaf rounds expand what they can of it instead of the tree
    // stopping at depth 1.
    s.begin_decision(&obs, Some(clock.now() + Duration::from_millis(10)), None, 0)
        .unwrap();
    let d = drive_timed(&mut ev, &mut s, &clock);
    assert!(d.stats.prebuild_cut && d.stats.budget_cut, "{:?}", d.stats);
    assert_eq!(
        d.stats.depth_built, 3,
        "the search may still descend to depth D-1"
    );
    assert!(d.stats.iterations > 1, "{:?}", d.stats);
    assert!(d.stats.online_expansions >= 1, "{:?}", d.stats);
    assert!(d.stats.model_calls.total_calls() > 3);
    assert_eq!(d.action.len(), 2);
    assert!(d.stats.model_time >= Duration::from_millis(3));

    // A deadline already past: the root level is still built, and an answer comes back.
    let now = clock.now();
    s.begin_decision(&obs, Some(now), None, 0).unwrap();
    let d = drive_timed(&mut ev, &mut s, &clock);
    assert_eq!(d.stats.iterations, 1);
    assert!(d.stats.budget_cut);
}

#[test]
fn a_deadline_cuts_the_iterations_and_no_deadline_runs_to_the_cap() {
    let (world, config) = small_random();
    let clock = ManualClock::new();
    let mut ev = WorldEvaluator::new(world);
    let mut s = EpisodeSearch::with_clock(ev.spec(), config, 1, Box::new(clock.clone())).unwrap();
    let obs = [0.0, 0.25, -0.5];
    s.begin_decision(&obs, None, Some(200), 0).unwrap();
    let full = drive_timed(&mut ev, &mut s, &clock);
    assert_eq!(full.stats.iterations, 200);
    assert!(!full.stats.budget_cut);
    assert!(
        full.stats.online_expansions > 0,
        "the iterations make model calls"
    );
    let start = clock.now();
    s.begin_decision(&obs, Some(start + Duration::from_millis(60)), Some(200), 0)
        .unwrap();
    let cut = drive_timed(&mut ev, &mut s, &clock);
    assert!(cut.stats.budget_cut);
    assert_eq!(cut.stats.depth_built, 3);
    assert!(
        cut.stats.iterations < 200 && cut.stats.iterations > 1,
        "{}",
        cut.stats.iterations
    );
}

#[test]
fn same_seed_same_tree_and_action() {
    let (world, config) = small_random();
    let obs = [0.5, -0.25, 0.0];
    let (d1, t1, _) = run(world.clone(), config.clone(), 42, &obs, 60);
    let (d2, t2, _) = run(world.clone(), config.clone(), 42, &obs, 60);
    assert_eq!(t1, t2);
    assert_eq!(d1, d2);
    let (_, t3, _) = run(world, config, 43, &obs, 60);
    assert_ne!(t1, t3, "another seed samples other codes");
}

fn shifted(d: &DecisionSnapshot) -> DecisionSnapshot {
    let mut d = d.clone();
    fn walk(d: &mut DecisionSnapshot) {
        d.depth -= 1;
        for c in &mut d.chances {
            for x in &mut c.children {
                walk(x);
            }
        }
    }
    walk(&mut d);
    d
}

#[test]
fn warm_tree_reroots_at_the_matching_predicted_state() {
    let (world, config) = small_random();
    let mut ev = WorldEvaluator::new(world);
    let mut s =
        EpisodeSearch::with_clock(ev.spec(), config, 9, Box::new(ManualClock::new())).unwrap();
    let obs = [0.0, 0.25, -0.5];
    let d1 = decide(&mut ev, &mut s, &obs, None, Some(100), 0).unwrap();
    let cold_calls = d1.stats.model_calls;
    let before = s.snapshot().unwrap();
    let chosen = root_chance(&before, d1.code);
    let child = chosen
        .children
        .iter()
        .max_by(|a, b| a.visit_weight.total_cmp(&b.visit_weight))
        .unwrap();
    // The observation after the macro: within tolerance of the predicted state.
    let next: Vec<f32> = child.state.iter().map(|x| x + 0.01).collect();
    s.begin_decision(&next, None, Some(100), 3).unwrap();
    let after = s.snapshot().unwrap();
    assert_eq!(
        after.root,
        shifted(child),
        "the subtree and its statistics are kept"
    );
    let d2 = plan(&mut ev, &mut s).unwrap();
    assert!(d2.stats.rerooted);
    assert!(d2.stats.reused_nodes > 1);
    assert!(d2.stats.reused_tables > 1);
    // Only the deepest level is constructed; the final macro is decoded at the observation.
    assert!(d2.stats.model_calls.decode_two.rows < cold_calls.decode_two.rows);
    assert_eq!(d2.stats.model_calls.decode_one.calls, 1);

    // Fewer than L executed actions, or an observation off every prediction: cold start.
    let d3 = decide(&mut ev, &mut s, &obs, None, Some(50), 1).unwrap();
    assert!(!d3.stats.rerooted);
    let far: Vec<f32> = obs.iter().map(|x| x + 7.0).collect();
    let d4 = decide(&mut ev, &mut s, &far, None, Some(50), 3).unwrap();
    assert!(!d4.stats.rerooted);
    assert_eq!(d4.stats.reused_nodes, 0);
}

#[test]
fn bad_inputs_and_protocol_errors_name_the_problem() {
    let (world, config) = small_random();
    let spec = world.spec;
    let bad = PlannerConfig {
        keep_ratio: 1.5,
        ..config.clone()
    };
    match EpisodeSearch::new(spec, bad, 0) {
        Err(PlannerError::Config { field, .. }) => assert_eq!(field, "keep_ratio"),
        other => panic!("{other:?}"),
    }
    let off = PlannerConfig {
        compat: Compat::Official,
        tree_discount: 0.998,
        ..config.clone()
    };
    assert!(matches!(
        EpisodeSearch::new(spec, off, 0),
        Err(PlannerError::Config {
            field: "tree_discount",
            ..
        })
    ));
    let json: PlannerConfig =
        serde_json::from_str(r#"{"depth": 5, "compat": "official"}"#).unwrap();
    assert_eq!(json.depth, 5);
    assert_eq!(json.compat, Compat::Official);
    assert_eq!(json.root_candidates, 16);
    assert!(serde_json::from_str::<PlannerConfig>(r#"{"dpeth": 5}"#).is_err());

    let mut s = EpisodeSearch::new(spec, config, 0).unwrap();
    assert!(matches!(
        s.begin_decision(&[0.0], None, None, 0),
        Err(PlannerError::Input {
            field: "observation",
            ..
        })
    ));
    assert!(matches!(
        s.begin_decision(&[0.0, f32::NAN, 0.0], None, None, 0),
        Err(PlannerError::Input {
            field: "observation",
            ..
        })
    ));
    assert!(matches!(
        s.begin_decision(&[0.0; 3], None, None, 4),
        Err(PlannerError::Input {
            field: "executed_actions",
            ..
        })
    ));
    s.begin_decision(&[0.0; 3], None, None, 0).unwrap();
    let Poll::NeedModel(req) = s.poll(None).unwrap() else {
        panic!()
    };
    assert!(matches!(req, ModelRequest::CodeProbs { .. }));
    // A response of the wrong shape is refused and the decision is dropped.
    let err = s
        .poll(Some(ModelResponse::Probs(vec![1.0; 3])))
        .unwrap_err();
    assert!(matches!(err, PlannerError::Response(_)), "{err}");
    assert!(!s.in_progress());
    assert!(matches!(s.poll(None), Err(PlannerError::Protocol(_))));
}

#[test]
fn the_best_decision_so_far_counts_the_iterations_done() {
    let (world, config) = small_random();
    let mut ev = WorldEvaluator::new(world);
    let mut s =
        EpisodeSearch::with_clock(ev.spec(), config, 3, Box::new(ManualClock::new())).unwrap();
    s.begin_decision(&[0.1, 0.2, 0.3], None, Some(50), 0)
        .unwrap();
    let mut resp = None;
    for _ in 0..40 {
        match s.poll(resp.take()).unwrap() {
            Poll::NeedModel(req) => resp = Some(ev.evaluate(&req).unwrap()),
            Poll::Done(_) => panic!("50 iterations took fewer than 40 model calls"),
        }
    }
    let so_far = s.best_so_far().expect("the root is expanded");
    assert!(so_far.stats.iterations >= 2, "{:?}", so_far.stats);
    loop {
        match s.poll(resp.take()).unwrap() {
            Poll::NeedModel(req) => resp = Some(ev.evaluate(&req).unwrap()),
            Poll::Done(d) => {
                assert_eq!(d.stats.iterations, 50);
                assert!(so_far.stats.iterations < 50);
                break;
            }
        }
    }
}

#[test]
fn a_tree_that_cannot_answer_falls_back_to_the_prior_argmax_and_keeps_its_tree() {
    let mut ev = WorldEvaluator::new(Peaked);
    let config = PlannerConfig {
        root_candidates: 4,
        ..PlannerConfig::default()
    };
    let mut s = EpisodeSearch::new(spec(4), config.clone(), 0).unwrap();
    assert_eq!(s.requests_to_answer(), 0, "no decision in progress");
    s.begin_decision(&[0.3], None, Some(20), 0).unwrap();
    // The root's expansion: code probs, outcome probs, decode; the answer after the third.
    let Poll::NeedModel(codes) = s.poll(None).unwrap() else {
        panic!("a tree search starts with a model call")
    };
    assert_eq!(s.requests_to_answer(), 3);
    let Poll::NeedModel(outcomes) = s.poll(Some(ev.evaluate(&codes).unwrap())).unwrap() else {
        panic!("outcome probs follow")
    };
    assert_eq!(outcomes.kind(), RequestKind::OutcomeProbs);
    assert_eq!(s.requests_to_answer(), 2);
    assert!(s.can_fall_back() && !s.has_answer());
    // The outcome probs are never delivered: the search falls back instead.
    ev.calls.clear();
    let first = s.fall_back().unwrap();
    assert_eq!(s.requests_to_answer(), 2);
    assert!(!s.can_fall_back(), "a fallback does not fall back again");
    let Poll::NeedModel(req) = first else {
        panic!("the fallback asks for the prior")
    };
    let mut resp = Some(ev.evaluate(&req).unwrap());
    let d = loop {
        match s.poll(resp.take()).unwrap() {
            Poll::NeedModel(r) => resp = Some(ev.evaluate(&r).unwrap()),
            Poll::Done(d) => break d,
        }
    };
    // The no-search ablation's answer (see no_search_mode_returns_the_prior_argmax_first_action).
    assert_eq!((d.code, d.action.clone()), (2, vec![0.2]));
    assert_eq!(
        ev.calls,
        vec![(RequestKind::CodeProbs, 1), (RequestKind::DecodeOne, 1)]
    );
    assert!(d.stats.prior_fallback, "{:?}", d.stats);
    // The tree is kept as an aborted one: the same observation resumes it (and can search),
    // another starts cold.
    let d2 = decide(&mut ev, &mut s, &[0.3], None, Some(20), 0).unwrap();
    assert!(
        d2.stats.resumed && !d2.stats.prior_fallback,
        "{:?}",
        d2.stats
    );
    assert_eq!(d2.stats.iterations, 20);
    // With the root expanded there is an answer: falling back is refused, and the decision
    // goes on untouched.
    s.begin_decision(&[0.7], None, Some(5), 0).unwrap();
    let mut resp = None;
    while !s.has_answer() {
        let Poll::NeedModel(r) = s.poll(resp.take()).unwrap() else {
            panic!("decided before the root was expanded")
        };
        resp = Some(ev.evaluate(&r).unwrap());
    }
    assert_eq!(s.requests_to_answer(), 0);
    assert!(matches!(s.fall_back(), Err(PlannerError::Protocol(_))));
    let d3 = plan_from(&mut ev, &mut s, resp);
    assert!(!d3.stats.resumed && !d3.stats.prior_fallback);
    assert_eq!(d3.stats.iterations, 5);
}

/// Finishes a decision whose next poll takes `resp`.
fn plan_from<E: Evaluator>(
    ev: &mut E,
    s: &mut EpisodeSearch,
    mut resp: Option<ModelResponse>,
) -> lmap_planner::Decision {
    loop {
        match s.poll(resp.take()).unwrap() {
            Poll::NeedModel(r) => resp = Some(ev.evaluate(&r).unwrap()),
            Poll::Done(d) => return d,
        }
    }
}
