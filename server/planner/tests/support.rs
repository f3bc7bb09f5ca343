//! The support penalty on a fake world whose untrained region promises a high return: the
//! plain search follows the promise, the support-aware search stays where the model knows the
//! answer.

use lmap_planner::fake::{uniform, FakeDecode, FakeWorld, WorldEvaluator};
use lmap_planner::{
    decide, EpisodeSearch, EvalError, Evaluator, ManualClock, ModelRequest, ModelResponse,
    ModelSpec, PlannerConfig, SupportMeasure,
};

const SPEC: ModelSpec = ModelSpec {
    obs_dim: 1,
    act_dim: 1,
    macro_len: 3,
    codebook_size: 2,
};

/// Root state 0 lies in the data. Code 0 stays at 0 and earns 0.2 per macro; code 1 leads to
/// state 2, outside the data, where the decoder (wrongly) promises 1.0 per macro forever. The
/// decoder reconstructs in-data states exactly and state 2 with an error of 1.0 per dimension,
/// as a decoder does far from its training data. The behaviour data took code 1 at state 0 one
/// time in ten, and the prior knows nothing of state 2 (uniform there).
struct UntrainedRegion;

impl FakeWorld for UntrainedRegion {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn code_probs(&self, s: &[f32]) -> Vec<f32> {
        if s[0] > 1.0 {
            uniform(2)
        } else {
            vec![0.9, 0.1]
        }
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        vec![1.0, 0.0]
    }
    fn decode(&self, s: &[f32], z: u32, _zp: Option<u32>) -> FakeDecode {
        let outside = s[0] > 1.0;
        let (r0, next, r1) = match (outside, z) {
            (true, _) => (1.0, 2.0, 1.0),
            (false, 0) => (0.2, 0.0, 0.2),
            (false, _) => (0.0, 2.0, 1.0),
        };
        FakeDecode {
            r0,
            s0: vec![if outside { s[0] - 1.0 } else { s[0] }],
            macro0: vec![z as f32; 3],
            r1,
            s1: vec![next],
            p_term: 0.0,
        }
    }
}

/// The same world with a decoder ensemble: its heads agree where the data is (state 0, either
/// code: the data took both there) and disagree by 1.0 on every return of the untrained region.
struct UntrainedRegionWithEnsemble;

impl FakeWorld for UntrainedRegionWithEnsemble {
    fn spec(&self) -> ModelSpec {
        SPEC
    }
    fn code_probs(&self, s: &[f32]) -> Vec<f32> {
        UntrainedRegion.code_probs(s)
    }
    fn outcome_probs(&self, s: &[f32], z: u32) -> Vec<f32> {
        UntrainedRegion.outcome_probs(s, z)
    }
    fn decode(&self, s: &[f32], z: u32, zp: Option<u32>) -> FakeDecode {
        UntrainedRegion.decode(s, z, zp)
    }
    fn r0_spread(&self, s: &[f32], _z: u32) -> Option<f32> {
        Some(if s[0] > 1.0 { 1.0 } else { 0.01 })
    }
}

fn first_action(support_penalty: f32) -> (f32, f32) {
    first_action_by(support_penalty, SupportMeasure::Reconstruction)
}

fn first_action_by(support_penalty: f32, support_measure: SupportMeasure) -> (f32, f32) {
    first_action_in(UntrainedRegion, support_penalty, support_measure).unwrap()
}

fn first_action_in(
    world: impl FakeWorld,
    support_penalty: f32,
    support_measure: SupportMeasure,
) -> Result<(f32, f32), lmap_planner::PlannerError> {
    first_action_with(
        &mut WorldEvaluator::new(world),
        support_penalty,
        support_measure,
    )
}

fn first_action_with(
    ev: &mut impl Evaluator,
    support_penalty: f32,
    support_measure: SupportMeasure,
) -> Result<(f32, f32), lmap_planner::PlannerError> {
    let config = PlannerConfig {
        root_candidates: 2,
        root_keep_ratio: 1.0,
        codes_per_state: 2,
        keep_ratio: 1.0,
        outcome_samples: 2,
        depth: 3,
        iterations: 50,
        support_penalty,
        support_measure,
        ..PlannerConfig::default()
    };
    let mut s = EpisodeSearch::with_clock(SPEC, config, 0, Box::new(ManualClock::new())).unwrap();
    let d = decide(ev, &mut s, &[0.0], None, None, 0)?;
    Ok((d.action[0], d.expected_return))
}

#[test]
fn the_plain_search_follows_the_untrained_regions_promise() {
    let (action, q) = first_action(0.0);
    assert_eq!(action, 1.0, "code 1 leads into the untrained region");
    assert!(q > 0.5, "the promised return is believed: {q}");
}

#[test]
fn the_support_aware_search_stays_where_the_model_knows_the_answer() {
    let (action, q) = first_action(1.0);
    assert_eq!(action, 0.0, "code 0 stays in the data");
    assert!(q < 0.5, "{q}");
}

#[test]
fn the_prior_measure_keeps_the_search_on_codes_the_data_took() {
    assert_eq!(first_action_by(0.0, SupportMeasure::Prior).0, 1.0);
    // −ln 0.1 − (−ln 0.9) ≈ 2.2 nats between the codes, and 0.69 at every state of the untrained
    // region: a β of 0.3 outweighs the promise however often code 1 is visited.
    let (action, q) = first_action_by(0.3, SupportMeasure::Prior);
    assert_eq!(action, 0.0, "code 0 is what the data did");
    assert!(q < 0.5, "{q}");
}

#[test]
fn the_ensemble_measure_keeps_the_search_where_the_decoders_agree() {
    let world = || UntrainedRegionWithEnsemble;
    let plain = first_action_in(world(), 0.0, SupportMeasure::Ensemble).unwrap();
    assert_eq!(plain.0, 1.0, "without the penalty the promise is followed");
    // The region promises 1.0 per macro with 1.0 of disagreement: at β = 1 it is worth 0 there,
    // less than the 0.2 per macro of staying in the data.
    let (action, q) = first_action_in(world(), 1.0, SupportMeasure::Ensemble).unwrap();
    assert_eq!(action, 0.0, "code 0 stays where the decoders agree");
    assert!(q < 0.5, "{q}");
}

/// Records, for every decode, whether it asked for the ensemble's spread.
struct SpreadAsked<W> {
    inner: WorldEvaluator<W>,
    asked: Vec<bool>,
}

impl<W: FakeWorld> Evaluator for SpreadAsked<W> {
    fn spec(&self) -> ModelSpec {
        self.inner.spec()
    }
    fn evaluate(&mut self, request: &ModelRequest) -> Result<ModelResponse, EvalError> {
        if let ModelRequest::Decode { with_spread, .. } = request {
            self.asked.push(*with_spread);
        }
        self.inner.evaluate(request)
    }
}

#[test]
fn only_a_search_that_reads_the_spread_asks_the_extra_heads_for_it() {
    for (penalty, measure, wanted) in [
        (1.0, SupportMeasure::Ensemble, true),
        (0.0, SupportMeasure::Ensemble, false),
        (1.0, SupportMeasure::Prior, false),
    ] {
        let mut ev = SpreadAsked {
            inner: WorldEvaluator::new(UntrainedRegionWithEnsemble),
            asked: Vec::new(),
        };
        first_action_with(&mut ev, penalty, measure).unwrap();
        let asked = ev.asked.iter().filter(|&&a| a).count();
        if wanted {
            assert!(asked > 0, "β = {penalty}, {measure:?}: no decode asked");
        } else {
            assert_eq!(
                asked,
                0,
                "β = {penalty}, {measure:?}: {} decodes",
                ev.asked.len()
            );
        }
    }
}

#[test]
fn the_ensemble_measure_on_a_model_without_an_ensemble_is_an_error_that_says_so() {
    let e = first_action_in(UntrainedRegion, 1.0, SupportMeasure::Ensemble).unwrap_err();
    assert!(e.to_string().contains("no decoder ensemble"), "{e}");
}

#[test]
fn a_negative_or_non_finite_penalty_is_refused_by_name() {
    for bad in [-0.1, f32::NAN, f32::INFINITY] {
        let config = PlannerConfig {
            support_penalty: bad,
            ..PlannerConfig::default()
        };
        let e = EpisodeSearch::new(
            ModelSpec {
                codebook_size: 16,
                ..SPEC
            },
            config,
            0,
        )
        .unwrap_err();
        assert!(e.to_string().contains("support_penalty"), "{e}");
    }
}
