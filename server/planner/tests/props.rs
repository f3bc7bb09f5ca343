//! Property tests: invariants of the tree over random fake models and random configurations.

use lmap_planner::fake::{RandomWorld, WorldEvaluator};
use lmap_planner::{
    plan, Compat, DecisionSnapshot, EpisodeSearch, ManualClock, ModelSpec, PlannerConfig,
    Selection, ValueBackup,
};
use proptest::prelude::*;

#[derive(Debug, Clone)]
struct Case {
    spec: ModelSpec,
    config: PlannerConfig,
    world_seed: u64,
    seed: u64,
    cap: u32,
    obs: Vec<f32>,
}

fn case() -> impl Strategy<Value = Case> {
    (1usize..=3, 1usize..=2, 1usize..=3, 2usize..=10)
        .prop_flat_map(|(o, a, l, k)| {
            let spec = ModelSpec {
                obs_dim: o,
                act_dim: a,
                macro_len: l,
                codebook_size: k,
            };
            (
                Just(spec),
                (
                    1..=k as u32,
                    0.1f32..=1.0,
                    1u32..=4,
                    1..=k as u32,
                    0.1f32..=1.0,
                    1u32..=4,
                ),
                (
                    any::<bool>(),
                    0.0f32..=1.0,
                    0.5f32..=2.0,
                    any::<bool>(),
                    any::<bool>(),
                ),
                (any::<bool>(), 1u32..=6, 0u32..=400, any::<bool>()),
                (any::<u64>(), any::<u64>(), 1u32..=40),
                proptest::collection::vec(-8i32..=8, o),
            )
        })
        .prop_map(|(spec, sizes, flags, par, seeds, obs)| {
            let (m, lam, n, b, mu, d) = sizes;
            let (widening, alpha, eps, official, puct) = flags;
            let (parallel, leaf_batch, extra_nodes, path_rewards) = par;
            let (world_seed, seed, cap) = seeds;
            let mut config = PlannerConfig {
                compat: if official {
                    Compat::Official
                } else {
                    Compat::Lmap
                },
                selection: if puct {
                    Selection::Puct
                } else {
                    Selection::Uct
                },
                root_candidates: m,
                root_keep_ratio: lam,
                outcome_samples: n,
                codes_per_state: b,
                keep_ratio: mu,
                depth: d,
                widening,
                widening_alpha: alpha,
                widening_epsilon: eps,
                parallel_expansion: parallel,
                leaf_batch,
                reroot_tolerance: 0.0,
                // The official planner backs up leaf returns only.
                value_backup: if path_rewards && !official {
                    ValueBackup::PathRewards
                } else {
                    ValueBackup::LeafReturns
                },
                ..PlannerConfig::default()
            };
            config.max_nodes = 1 + m.max(b) + d + 1 + extra_nodes;
            Case {
                spec,
                config,
                world_seed,
                seed,
                cap,
                obs: obs.into_iter().map(|x| x as f32 * 0.25).collect(),
            }
        })
}

fn walk<'a>(d: &'a DecisionSnapshot, out: &mut Vec<&'a DecisionSnapshot>) {
    out.push(d);
    for c in &d.chances {
        for x in &c.children {
            walk(x, out);
        }
    }
}

fn near(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * (1.0 + a.abs().max(b.abs()))
}

/// Checks the invariants of one tree; `cold` = built from scratch by this decision.
fn check_tree(
    c: &Case,
    root: &DecisionSnapshot,
    iterations: u32,
    cold: bool,
) -> Result<(), TestCaseError> {
    let mut nodes = Vec::new();
    walk(root, &mut nodes);
    let mut leaf_evals = 0;
    for d in &nodes {
        leaf_evals += d.leaf_evals;
        prop_assert!(d.expanded || d.chances.is_empty());
        // Visits add up: the backups through d that did not start at d went into its children.
        let into_children: f64 = d.chances.iter().map(|x| x.visits - x.create_weight).sum();
        prop_assert!(
            near(into_children, d.visit_weight - d.leaf_weight),
            "node at depth {}: children got {into_children}, node saw {} - {}",
            d.depth,
            d.visit_weight,
            d.leaf_weight
        );
        for ch in &d.chances {
            let below: f64 = ch.children.iter().map(|x| x.visit_weight).sum();
            prop_assert!(
                near(ch.visits, ch.create_weight + below),
                "chance {}: {} vs {} + {below}",
                ch.code,
                ch.visits,
                ch.create_weight
            );
            // RandomWorld returns lie in [-1, 1]; q and every discounted backup stay inside. A
            // path-reward backup adds γ^L·(G' − R̂1) per level below: at most 2 per level.
            let q_bound = match c.config.value_backup {
                ValueBackup::LeafReturns => 1.0,
                ValueBackup::PathRewards => 1.0 + 2.0 * c.config.depth as f64,
            };
            prop_assert!(
                ch.q.is_finite() && ch.q.abs() <= q_bound + 1e-9,
                "q {}",
                ch.q
            );
            prop_assert!(d.value >= -1.0 - 1e-9 && d.value <= 1.0 + 1e-9);
            // Widening respects its test: it only fired while |C| < ε·N^α (N only grows).
            let bound =
                c.config.widening_epsilon as f64 * ch.visits.powf(c.config.widening_alpha as f64);
            if !c.config.widening {
                prop_assert_eq!(ch.widenings, 0);
            } else if ch.widenings > 0 {
                match c.config.compat {
                    Compat::Lmap => {
                        prop_assert!(
                            ((ch.distinct_outcomes - 1) as f64) < bound + 1e-9,
                            "|C| {} bound {bound}",
                            ch.distinct_outcomes
                        );
                        prop_assert_eq!(ch.outcomes, c.config.outcome_samples + ch.widenings);
                    }
                    Compat::Official => {
                        prop_assert!((d.chances.len() as f64) < bound + 1e-9);
                        prop_assert_eq!(ch.outcomes, c.config.outcome_samples);
                    }
                }
            }
            if c.config.compat == Compat::Lmap {
                prop_assert!(ch.distinct_outcomes <= ch.initial_distinct + ch.widenings);
            }
            prop_assert!(ch.children.len() as u32 <= ch.distinct_outcomes.max(1) + ch.widenings);
        }
    }
    if cold {
        prop_assert_eq!(leaf_evals, iterations, "one leaf evaluation per iteration");
    }
    Ok(())
}

fn shifted(d: &DecisionSnapshot) -> DecisionSnapshot {
    let mut d = d.clone();
    fn go(d: &mut DecisionSnapshot) {
        d.depth -= 1;
        for c in &mut d.chances {
            for x in &mut c.children {
                go(x);
            }
        }
    }
    go(&mut d);
    d
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn tree_invariants_hold(c in case()) {
        let mut ev = WorldEvaluator::new(RandomWorld::new(c.spec, c.world_seed));
        let mut s = EpisodeSearch::with_clock(c.spec, c.config.clone(), c.seed, Box::new(ManualClock::new())).unwrap();
        s.begin_decision(&c.obs, None, Some(c.cap), 0).unwrap();
        let d = plan(&mut ev, &mut s).unwrap();
        let snap = s.snapshot().unwrap();
        prop_assert!(snap.decision_nodes + snap.chance_nodes <= c.config.max_nodes as usize);
        prop_assert_eq!(d.stats.nodes as usize, snap.decision_nodes + snap.chance_nodes);
        prop_assert!(d.stats.iterations <= c.cap);
        if !d.stats.node_budget_hit && d.stats.depth_built > 1 {
            prop_assert_eq!(d.stats.iterations, c.cap);
        }
        prop_assert_eq!(d.action.len(), c.spec.act_dim);
        prop_assert_eq!(&d.action[..], &d.macro_actions[..c.spec.act_dim]);
        check_tree(&c, &snap.root, d.stats.iterations, true)?;
        // The decision is the most visited root code.
        let best = snap.root.chances.iter().map(|x| x.visits).fold(f64::NEG_INFINITY, f64::max);
        let chosen = snap.root.chances.iter().find(|x| x.code == d.code).unwrap();
        prop_assert_eq!(chosen.visits, best);

        // Same seed, same inputs: the same tree.
        let mut ev2 = WorldEvaluator::new(RandomWorld::new(c.spec, c.world_seed));
        let mut s2 = EpisodeSearch::with_clock(c.spec, c.config.clone(), c.seed, Box::new(ManualClock::new())).unwrap();
        s2.begin_decision(&c.obs, None, Some(c.cap), 0).unwrap();
        let d2 = plan(&mut ev2, &mut s2).unwrap();
        prop_assert_eq!(&d, &d2);
        prop_assert_eq!(&snap, &s2.snapshot().unwrap());

        // Re-rooting at an existing child of the chosen code keeps its subtree's statistics.
        // (Official widening adds token-0 children that are not predicted next states, so
        // re-rooting cannot match them.)
        let matchable = c.config.compat == Compat::Lmap || !c.config.widening;
        if let Some(child) = chosen.children.first().filter(|_| matchable) {
            s.begin_decision(&child.state, None, Some(c.cap), c.spec.macro_len).unwrap();
            let stats = s.decision_stats().unwrap().clone();
            let after = s.snapshot().unwrap();
            if stats.rerooted {
                prop_assert_eq!(&after.root, &shifted(child));
                prop_assert_eq!(stats.reused_nodes as usize, after.decision_nodes + after.chance_nodes);
            } else {
                // Only a subtree too close to the node budget is refused.
                let mut sub = Vec::new();
                walk(child, &mut sub);
                let n: usize = sub.len() + sub.iter().map(|x| x.chances.len()).sum::<usize>();
                let bound = (c.config.depth + 2) as usize + [c.config.root_candidates, c.config.codes_per_state].into_iter().max().unwrap() as usize;
                prop_assert!(n + bound > c.config.max_nodes as usize, "re-root refused for {n} nodes");
            }
            let d3 = plan(&mut ev, &mut s).unwrap();
            let snap3 = s.snapshot().unwrap();
            prop_assert!(snap3.decision_nodes + snap3.chance_nodes <= c.config.max_nodes as usize);
            check_tree(&c, &snap3.root, d3.stats.iterations, !stats.rerooted)?;
        }
    }
}
