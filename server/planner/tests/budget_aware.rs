//! Budget-aware expansion: pre-construct fewer levels and let the search expand deeper nodes
//! online, where its selections go.

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{decide, EpisodeSearch, ModelSpec, PlannerConfig};

fn spec() -> ModelSpec {
    ModelSpec {
        obs_dim: 2,
        act_dim: 1,
        macro_len: 3,
        codebook_size: 32,
    }
}

fn decode_rows(prebuild: u32, depth: u32, leaf_batch: u32) -> (u64, lmap_planner::Decision) {
    let mut ev = WorldEvaluator::new(RandomWorld::new(spec(), 5));
    let config = PlannerConfig {
        depth,
        prebuild_depth: prebuild,
        leaf_batch,
        iterations: 60,
        ..Default::default()
    };
    let mut search = EpisodeSearch::new(spec(), config, 1).unwrap();
    let d = decide(&mut ev, &mut search, &[0.5, -0.25], None, None, 1).unwrap();
    (d.stats.model_calls.decode_two.rows, d)
}

#[test]
fn fewer_prebuilt_levels_expand_online_and_still_reach_full_depth() {
    let (full_rows, full) = decode_rows(0, 4, 1);
    let (lean_rows, lean) = decode_rows(1, 4, 1);
    assert_eq!(
        full.stats.online_expansions, 0,
        "a full pre-construction leaves nothing to expand"
    );
    assert!(lean.stats.online_expansions > 10, "{:?}", lean.stats);
    assert_eq!(
        lean.stats.depth_built, 4,
        "the search may still descend to depth D-1"
    );
    assert!(
        lean_rows * 2 < full_rows,
        "lean {lean_rows} vs full {full_rows} decode rows"
    );
    assert_eq!(lean.stats.iterations, 60);
}

#[test]
fn online_expansion_rounds_batch_leaves() {
    let (_, one) = decode_rows(1, 4, 1);
    let (_, batched) = decode_rows(1, 4, 8);
    let calls = |d: &lmap_planner::Decision| d.stats.model_calls.decode_two.calls;
    assert!(
        calls(&batched) * 3 < calls(&one),
        "{} vs {} decode calls",
        calls(&batched),
        calls(&one)
    );
}

#[test]
fn prebuild_depth_zero_or_above_depth_means_all_levels() {
    let a = PlannerConfig {
        depth: 3,
        prebuild_depth: 0,
        ..Default::default()
    };
    let b = PlannerConfig {
        depth: 3,
        prebuild_depth: 7,
        ..Default::default()
    };
    let c = PlannerConfig {
        depth: 3,
        prebuild_depth: 2,
        ..Default::default()
    };
    assert_eq!(
        (
            a.prebuild_levels(),
            b.prebuild_levels(),
            c.prebuild_levels()
        ),
        (3, 3, 2)
    );
}

#[test]
fn a_decision_cut_during_full_pre_construction_answers_from_the_root_level() {
    use lmap_planner::{Compat, Evaluator, Poll};
    let mut ev = WorldEvaluator::new(RandomWorld::new(spec(), 5));
    let config = PlannerConfig {
        compat: Compat::Official,
        depth: 3,
        prebuild_depth: 0,
        ..Default::default()
    };
    let mut search = EpisodeSearch::new(spec(), config, 1).unwrap();
    search.begin_decision(&[0.5, -0.25], None, None, 1).unwrap();
    let (mut before_root_level, mut from_root_level) = (0, 0);
    let mut poll = search.poll(None).unwrap();
    while let Poll::NeedModel(req) = poll {
        // The root is expanded once every level is built; the search's own calls come after.
        if !search.can_fall_back() {
            break;
        }
        match search.best_so_far() {
            None => {
                assert_eq!(from_root_level, 0, "an answer, once there, stays");
                before_root_level += 1;
            }
            Some(d) => {
                assert!(search.has_answer());
                assert!(d.action.iter().all(|a| a.is_finite()));
                from_root_level += 1;
            }
        }
        poll = search.poll(Some(ev.evaluate(&req).unwrap())).unwrap();
    }
    // Codes, outcomes and the decode of the root, then the deeper levels' requests.
    assert_eq!(before_root_level, 3);
    assert!(from_root_level > 0, "the deeper levels took no model call");
}
