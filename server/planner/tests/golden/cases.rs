//! The golden cases: seeded searches over a fake model, each with its whole tree as JSON. Shared
//! by the test (`tests/golden.rs`, which compares) and the bless command
//! (`examples/bless_golden.rs`, which writes `tests/golden/NAME.json`).

use std::path::PathBuf;

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{
    decide, Compat, EpisodeSearch, ManualClock, ModelSpec, PlannerConfig, Selection,
};
use serde_json::{json, Value};

/// Where the stored tree of case `name` lives.
pub fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("golden")
        .join(format!("{name}.json"))
}

/// The decision and the whole tree of one seeded search.
fn run(config: PlannerConfig, seed: u64) -> Value {
    let spec = ModelSpec {
        obs_dim: 2,
        act_dim: 2,
        macro_len: 3,
        codebook_size: 10,
    };
    let mut ev = WorldEvaluator::new(RandomWorld::new(spec, 21));
    let mut s =
        EpisodeSearch::with_clock(spec, config, seed, Box::new(ManualClock::new())).unwrap();
    let d = decide(&mut ev, &mut s, &[0.25, -0.5], None, Some(30), 0).unwrap();
    json!({
        "decision": {
            "code": d.code,
            "action": d.action,
            "macro_actions": d.macro_actions,
            "expected_return": d.expected_return,
            "iterations": d.stats.iterations,
            "widenings": d.stats.widenings,
            "online_expansions": d.stats.online_expansions,
            "model_calls": d.stats.model_calls,
        },
        "tree": s.snapshot().unwrap(),
    })
}

fn base() -> PlannerConfig {
    PlannerConfig {
        root_candidates: 6,
        outcome_samples: 3,
        codes_per_state: 3,
        depth: 3,
        widening_alpha: 0.5,
        ..PlannerConfig::default()
    }
}

/// The names of the cases.
pub const NAMES: [&str; 3] = ["lmap_uct", "official_uct", "lmap_puct_leaf4"];

/// The tree of case `name`.
pub fn case(name: &str) -> Value {
    match name {
        "lmap_uct" => run(base(), 3),
        "official_uct" => run(
            PlannerConfig {
                compat: Compat::Official,
                // One kept root code so that the official widening fires too.
                root_candidates: 2,
                ..base()
            },
            3,
        ),
        "lmap_puct_leaf4" => run(
            PlannerConfig {
                selection: Selection::Puct,
                leaf_batch: 4,
                ..base()
            },
            5,
        ),
        other => panic!("no golden case {other}"),
    }
}
