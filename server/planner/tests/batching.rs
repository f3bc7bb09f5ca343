//! Batching: many searches merged by a toy executor into forward passes of up to 64 rows give
//! exactly the trees and actions of each search evaluated alone, one row per call; and
//! leaf-parallel rounds fill batches inside a single search.

use lmap_planner::fake::{FakeDecode, FakeWorld, RandomWorld, WorldEvaluator};
use lmap_planner::{
    Decision, EpisodeSearch, Evaluator, ManualClock, ModelRequest, ModelResponse, ModelSpec,
    PlannerConfig, Poll, RequestKind, TreeSnapshot,
};

fn world() -> RandomWorld {
    RandomWorld::new(
        ModelSpec {
            obs_dim: 2,
            act_dim: 2,
            macro_len: 3,
            codebook_size: 12,
        },
        5,
    )
}

fn config(leaf_batch: u32) -> PlannerConfig {
    PlannerConfig {
        root_candidates: 8,
        outcome_samples: 3,
        codes_per_state: 3,
        widening_alpha: 0.6,
        leaf_batch,
        ..PlannerConfig::default()
    }
}

fn new_search(seed: u64, leaf_batch: u32) -> EpisodeSearch {
    EpisodeSearch::with_clock(
        world().spec,
        config(leaf_batch),
        seed,
        Box::new(ManualClock::new()),
    )
    .unwrap()
}

fn obs(i: usize) -> Vec<f32> {
    vec![0.25 * i as f32 - 0.5, 0.5 - 0.25 * (i % 3) as f32]
}

/// Evaluates a request one row at a time and concatenates the answers.
fn row_by_row(ev: &mut WorldEvaluator<RandomWorld>, req: &ModelRequest) -> ModelResponse {
    let o = ev.spec().obs_dim;
    let parts: Vec<ModelResponse> = (0..req.rows(o))
        .map(|i| ev.evaluate(&req.slice(o, i..i + 1)).unwrap())
        .collect();
    ModelResponse::concat(parts).unwrap()
}

fn alone(seed: u64, i: usize, leaf_batch: u32) -> (Vec<Decision>, TreeSnapshot) {
    let mut ev = WorldEvaluator::new(world());
    let mut s = new_search(seed, leaf_batch);
    let mut out = Vec::new();
    let mut o = obs(i);
    for step in 0..2 {
        s.begin_decision(&o, None, Some(40), if step == 0 { 0 } else { 3 })
            .unwrap();
        let mut resp = None;
        loop {
            match s.poll(resp.take()).unwrap() {
                Poll::NeedModel(req) => resp = Some(row_by_row(&mut ev, &req)),
                Poll::Done(d) => {
                    out.push(d);
                    break;
                }
            }
        }
        // Second decision from a predicted next state, to exercise warm trees too.
        let snap = s.snapshot().unwrap();
        let code = out[step].code;
        let c = snap.root.chances.iter().find(|c| c.code == code).unwrap();
        if let Some(child) = c.children.first() {
            o = child.state.clone();
        }
    }
    (out, s.snapshot().unwrap())
}

/// A toy executor: every round, gather the pending request of every search, merge requests of
/// one kind, run them in chunks of at most 64 rows, and hand each search its rows.
fn together(seeds: &[u64], leaf_batch: u32) -> Vec<(Vec<Decision>, TreeSnapshot)> {
    let mut ev = WorldEvaluator::new(world());
    let spec = ev.spec();
    let o = spec.obs_dim;
    let n = seeds.len();
    let mut searches: Vec<EpisodeSearch> =
        seeds.iter().map(|&s| new_search(s, leaf_batch)).collect();
    let mut decisions: Vec<Vec<Decision>> = vec![Vec::new(); n];
    let mut next_obs: Vec<Vec<f32>> = (0..n).map(obs).collect();
    let mut merged_rows = Vec::new();
    for step in 0..2 {
        let mut pending: Vec<Option<ModelRequest>> = vec![None; n];
        for i in 0..n {
            searches[i]
                .begin_decision(&next_obs[i], None, Some(40), if step == 0 { 0 } else { 3 })
                .unwrap();
            match searches[i].poll(None).unwrap() {
                Poll::NeedModel(r) => pending[i] = Some(r),
                Poll::Done(d) => decisions[i].push(d),
            }
        }
        while pending.iter().any(|p| p.is_some()) {
            let mut responses: Vec<Option<ModelResponse>> = vec![None; n];
            for kind in [
                RequestKind::CodeProbs,
                RequestKind::OutcomeProbs,
                RequestKind::DecodeOne,
                RequestKind::DecodeTwo,
            ] {
                let members: Vec<usize> = (0..n)
                    .filter(|&i| pending[i].as_ref().is_some_and(|r| r.kind() == kind))
                    .collect();
                if members.is_empty() {
                    continue;
                }
                let parts: Vec<ModelRequest> = members
                    .iter()
                    .map(|&i| pending[i].take().unwrap())
                    .collect();
                let rows: Vec<usize> = parts.iter().map(|r| r.rows(o)).collect();
                let merged = ModelRequest::concat(&parts).unwrap();
                let total = merged.rows(o);
                let mut chunks = Vec::new();
                let mut start = 0;
                while start < total {
                    let end = (start + 64).min(total);
                    let part = merged.slice(o, start..end);
                    merged_rows.push(end - start);
                    chunks.push(ev.evaluate(&part).unwrap());
                    start = end;
                }
                let whole = ModelResponse::concat(chunks).unwrap();
                for (i, r) in members.into_iter().zip(whole.split(&spec, &rows).unwrap()) {
                    responses[i] = Some(r);
                }
            }
            for i in 0..n {
                if let Some(r) = responses[i].take() {
                    match searches[i].poll(Some(r)).unwrap() {
                        Poll::NeedModel(req) => pending[i] = Some(req),
                        Poll::Done(d) => decisions[i].push(d),
                    }
                }
            }
        }
        for i in 0..n {
            let snap = searches[i].snapshot().unwrap();
            let code = decisions[i][step].code;
            let c = snap.root.chances.iter().find(|c| c.code == code).unwrap();
            if let Some(child) = c.children.first() {
                next_obs[i] = child.state.clone();
            }
        }
    }
    assert!(merged_rows.contains(&64), "some forward passes are full");
    (0..n)
        .map(|i| (decisions[i].clone(), searches[i].snapshot().unwrap()))
        .collect()
}

#[test]
fn merged_batches_of_64_match_one_row_at_a_time() {
    let seeds = [1u64, 2, 3, 4, 5, 6];
    for leaf_batch in [1, 8] {
        let merged = together(&seeds, leaf_batch);
        for (i, &seed) in seeds.iter().enumerate() {
            let (d, t) = alone(seed, i, leaf_batch);
            assert_eq!(
                t, merged[i].1,
                "leaf_batch {leaf_batch}, search {i}: trees differ"
            );
            assert_eq!(d.len(), merged[i].0.len());
            for (a, b) in d.iter().zip(&merged[i].0) {
                assert_eq!(a.code, b.code);
                assert_eq!(a.action, b.action);
                assert_eq!(a.expected_return, b.expected_return);
                assert_eq!(a.stats.iterations, b.stats.iterations);
                assert_eq!(a.stats.model_calls, b.stats.model_calls);
            }
            assert!(d[1].stats.rerooted, "second decision re-roots");
        }
    }
}

/// Every sampled outcome leads to a new state, so widening always needs an online expansion.
struct Fresh;

impl FakeWorld for Fresh {
    fn spec(&self) -> ModelSpec {
        ModelSpec {
            obs_dim: 2,
            act_dim: 1,
            macro_len: 3,
            codebook_size: 64,
        }
    }
    fn code_probs(&self, _s: &[f32]) -> Vec<f32> {
        vec![1.0 / 64.0; 64]
    }
    fn outcome_probs(&self, _s: &[f32], _z: u32) -> Vec<f32> {
        vec![1.0 / 64.0; 64]
    }
    fn decode(&self, s: &[f32], z: u32, zp: Option<u32>) -> FakeDecode {
        let zp = zp.unwrap_or(0) as f32;
        FakeDecode {
            r0: (z % 7) as f32 / 7.0,
            s0: s.to_vec(),
            macro0: vec![z as f32; 3],
            r1: (zp as u32 % 5) as f32 / 5.0,
            s1: vec![s[0] * 0.5 + zp, s[1] * 0.5 + z as f32],
            p_term: 0.0,
        }
    }
}

#[test]
fn leaf_parallel_rounds_fill_batches() {
    let mut runs = Vec::new();
    for leaf_batch in [1u32, 16] {
        let mut ev = WorldEvaluator::new(Fresh);
        let config = PlannerConfig {
            widening_alpha: 1.0,
            leaf_batch,
            ..PlannerConfig::default()
        };
        let mut s =
            EpisodeSearch::with_clock(Fresh.spec(), config, 7, Box::new(ManualClock::new()))
                .unwrap();
        let d = lmap_planner::decide(&mut ev, &mut s, &[0.0, 0.0], None, Some(100), 0).unwrap();
        assert_eq!(d.stats.depth_built, 3);
        assert!(d.stats.online_expansions > 0);
        // Outcome-probability rows per call once pre-construction (3 levels × 3 calls) is done.
        let search_rows: Vec<usize> = ev.calls[9..]
            .iter()
            .filter(|(k, _)| *k == RequestKind::OutcomeProbs)
            .map(|(_, r)| *r)
            .collect();
        runs.push((d.stats.iterations, d.stats.model_calls, search_rows));
    }
    let (it1, c1, rows1) = &runs[0];
    let (it16, c16, rows16) = &runs[1];
    assert_eq!(*it1, 100);
    assert_eq!(*it16, 100);
    // One leaf per call: at most B = 4 rows. Sixteen leaves per round: larger, fewer calls.
    assert!(rows1.iter().all(|&r| r <= 4), "{rows1:?}");
    assert!(rows16.iter().any(|&r| r > 16), "{rows16:?}");
    assert!(
        c16.total_calls() * 4 < c1.total_calls(),
        "{c1:?} vs {c16:?}"
    );
}
