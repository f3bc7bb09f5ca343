//! An aborted decision keeps its tree: a decision at the same observation resumes it; a decision cut by
//! its deadline keeps it for the next observation too.

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{plan, EpisodeSearch, Evaluator, ModelSpec, PlannerConfig, Poll};

fn spec() -> ModelSpec {
    ModelSpec {
        obs_dim: 2,
        act_dim: 1,
        macro_len: 3,
        codebook_size: 32,
    }
}

fn config() -> PlannerConfig {
    PlannerConfig {
        depth: 3,
        prebuild_depth: 1,
        leaf_batch: 4,
        ..Default::default()
    }
}

/// Answers `polls` model requests of the decision in progress, which must not finish meanwhile.
fn answer(ev: &mut WorldEvaluator<RandomWorld>, search: &mut EpisodeSearch, polls: usize) {
    let mut resp = None;
    for _ in 0..polls {
        match search.poll(resp.take()).unwrap() {
            Poll::NeedModel(req) => resp = Some(ev.evaluate(&req).unwrap()),
            Poll::Done(_) => panic!("the decision finished after {polls} polls"),
        }
    }
}

/// Starts a decision and answers `polls` model requests, then aborts it.
fn aborted_search(
    ev: &mut WorldEvaluator<RandomWorld>,
    obs: &[f32],
    polls: usize,
) -> EpisodeSearch {
    let mut search = EpisodeSearch::new(spec(), config(), 3).unwrap();
    search.begin_decision(obs, None, Some(100), 1).unwrap();
    answer(ev, &mut search, polls);
    search.abort_decision();
    search
}

#[test]
fn the_same_observation_resumes_the_aborted_tree() {
    let mut ev = WorldEvaluator::new(RandomWorld::new(spec(), 9));
    let obs = [0.25, -0.5];
    let mut search = aborted_search(&mut ev, &obs, 12);
    let kept = search.nodes();
    assert!(kept > 1, "the aborted search had built a tree");
    search.begin_decision(&obs, None, Some(100), 1).unwrap();
    let d = plan(&mut ev, &mut search).unwrap();
    assert!(d.stats.resumed);
    assert_eq!(d.stats.reused_nodes as usize, kept);
    assert!(d.stats.nodes as usize >= kept);
}

#[test]
fn a_decision_aborted_in_the_middle_of_a_round_resumes_with_a_whole_search() {
    // Aborted at every point of its pre-construction and of its first leaf rounds: the resumed
    // decision runs its own 100 iterations. (A leaf left marked as awaiting its expansion made
    // every descent collide with it, and the decision answered at once with none.)
    for polls in 1..40 {
        let mut ev = WorldEvaluator::new(RandomWorld::new(spec(), 9));
        let obs = [0.25, -0.5];
        let mut search = aborted_search(&mut ev, &obs, polls);
        search.begin_decision(&obs, None, Some(100), 1).unwrap();
        let d = plan(&mut ev, &mut search).unwrap();
        assert!(d.stats.resumed, "aborted after {polls} polls");
        assert_eq!(
            d.stats.iterations, 100,
            "aborted after {polls} polls: {:?}",
            d.stats
        );
    }
}

#[test]
fn another_observation_starts_cold() {
    let mut ev = WorldEvaluator::new(RandomWorld::new(spec(), 9));
    let mut search = aborted_search(&mut ev, &[0.25, -0.5], 12);
    search
        .begin_decision(&[0.5, 0.5], None, Some(100), 1)
        .unwrap();
    let d = plan(&mut ev, &mut search).unwrap();
    assert!(!d.stats.resumed && d.stats.reused_nodes == 0);
}

/// A decision cut after `polls` model requests (answered with its best so far) and its tree kept as
/// answered, with the evaluator and the predicted state of a child below the answer; None when the
/// answer has no child yet.
fn cut_search(
    obs: &[f32],
    polls: usize,
) -> Option<(EpisodeSearch, WorldEvaluator<RandomWorld>, Vec<f32>)> {
    let mut ev = WorldEvaluator::new(RandomWorld::new(spec(), 9));
    let mut search = EpisodeSearch::new(spec(), config(), 3).unwrap();
    search.begin_decision(obs, None, Some(100), 1).unwrap();
    answer(&mut ev, &mut search, polls);
    let answer = search.best_so_far()?;
    let snapshot = search.snapshot()?;
    let chosen = snapshot
        .root
        .chances
        .iter()
        .find(|c| c.code == answer.code)?;
    let next = chosen.children.first()?.state.clone();
    search.keep_answered();
    Some((search, ev, next))
}

#[test]
fn a_decision_cut_by_its_deadline_lets_the_next_observation_re_root() {
    // The observation after the chosen macro re-roots below it, and a retry at the same observation
    // resumes the tree. (A cut decision used to keep its tree as aborted: the next observation
    // started cold.)
    let obs = [0.25, -0.5];
    let polls = (8..40)
        .find(|&p| cut_search(&obs, p).is_some())
        .expect("a cut point with a child below its answer");

    let (mut search, mut ev, _) = cut_search(&obs, polls).unwrap();
    search.begin_decision(&obs, None, Some(100), 1).unwrap();
    let d = plan(&mut ev, &mut search).unwrap();
    assert!(d.stats.resumed, "cut after {polls} polls: {:?}", d.stats);

    let (mut search, mut ev, next) = cut_search(&obs, polls).unwrap();
    search.begin_decision(&next, None, Some(100), 3).unwrap();
    let d = plan(&mut ev, &mut search).unwrap();
    assert!(d.stats.rerooted, "cut after {polls} polls: {:?}", d.stats);
    assert!(d.stats.reused_nodes > 1);
}
