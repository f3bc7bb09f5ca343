//! Golden trees: seeded searches over a fake model compared against stored snapshots of the whole
//! tree (visit counts, Q values, children) in `tests/golden/`. Regenerate deliberately with
//! `LMAP_BLESS=1 cargo test -p lmap-server --test planner_golden` and review the diff.

use std::path::PathBuf;

use lmap_server::planner::fake::{RandomWorld, WorldEvaluator};
use lmap_server::planner::{
    decide, Compat, EpisodeSearch, ManualClock, ModelSpec, PlannerConfig, Selection,
};
use serde_json::{json, Value};

fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("golden")
        .join(format!("{name}.json"))
}

/// Structural equality with a relative tolerance on numbers (float formatting round-trips, but
/// `ln`/`powf` may differ in the last bit across platforms).
fn close(a: &Value, b: &Value, path: &str) -> Result<(), String> {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            if (x - y).abs() <= 1e-9 * (1.0 + x.abs().max(y.abs())) {
                Ok(())
            } else {
                Err(format!("{path}: {x} != {y}"))
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            if x.len() != y.len() {
                return Err(format!("{path}: length {} != {}", x.len(), y.len()));
            }
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                close(p, q, &format!("{path}[{i}]"))?;
            }
            Ok(())
        }
        (Value::Object(x), Value::Object(y)) => {
            if x.len() != y.len() {
                return Err(format!("{path}: fields differ"));
            }
            for (k, v) in x {
                let w = y.get(k).ok_or_else(|| format!("{path}.{k} missing"))?;
                close(v, w, &format!("{path}.{k}"))?;
            }
            Ok(())
        }
        _ if a == b => Ok(()),
        _ => Err(format!("{path}: {a} != {b}")),
    }
}

fn check(name: &str, config: PlannerConfig, seed: u64) {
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
    let got = json!({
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
    });
    let path = golden_path(name);
    if std::env::var_os("LMAP_BLESS").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_string_pretty(&got).unwrap() + "\n").unwrap();
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|_| {
        panic!(
            "{} is missing; run with LMAP_BLESS=1 to create it",
            path.display()
        )
    });
    let want: Value = serde_json::from_str(&text).unwrap();
    if let Err(e) = close(&got, &want, name) {
        panic!("golden tree {name} changed: {e}");
    }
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

#[test]
fn golden_lmap() {
    check("lmap_uct", base(), 3);
}

#[test]
fn golden_official() {
    let config = PlannerConfig {
        compat: Compat::Official,
        // One kept root code so that the official widening fires too.
        root_candidates: 2,
        ..base()
    };
    check("official_uct", config, 3);
}

#[test]
fn golden_puct_leaf_parallel() {
    let config = PlannerConfig {
        selection: Selection::Puct,
        leaf_batch: 4,
        ..base()
    };
    check("lmap_puct_leaf4", config, 5);
}
