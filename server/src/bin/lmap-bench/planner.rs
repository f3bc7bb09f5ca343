//! `lmap-bench planner`: decision latency over depth × iterations × leaf parallelism, and budget adherence.

use std::time::{Duration, Instant};

use anyhow::Result;
use lmap_models::checkpoint::Checkpoint;
use lmap_models::config::ModelConfig;
use lmap_models::measure::hopper_manifest;
use lmap_models::InferenceModel;
use lmap_planner::{decide, EpisodeSearch, Evaluator, PlannerConfig};
use lmap_server::model::ModelEvaluator;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Device;

use super::{flops, matmul_peak, percentile, random_obs};

pub(crate) fn planner_bench(
    presets: &[String],
    reps: usize,
    full: bool,
    budget_decisions: usize,
) -> Result<()> {
    println!(
        "lmap-bench planner: random-weight models, hopper shapes (O=11, A=3, L=3), 1 thread, fp32"
    );
    println!("paper planner settings (M=16, λ=0.5, N=4, B=4, μ=0.5), cold trees (a fresh search per decision)");
    println!("inference defaults: shared prefixes and duplicate merging on; GFLOP counts the work actually run");
    for preset in presets {
        let model = ModelConfig::preset(preset)?;
        let peak = matmul_peak(512, model.width as i64);
        let mut eval = ModelEvaluator::new(InferenceModel::new(Checkpoint::untrained(
            hopper_manifest(model.clone()),
            Device::Cpu,
        )?));
        let spec = eval.spec();
        println!("\n== preset {preset} (width {}, layers {}, K {}): matmul peak [512×{e}]×[{e}×{}] = {peak:.1} GFLOP/s", model.width, model.decoder_layers, model.codebook_size, 4 * model.width, e = model.width);
        println!(
            "{:>2} {:>5} {:>4} | {:>9} {:>9} | {:>8} {:>8} | {:>5} {:>7} {:>9} | {:>7} {:>7} | {:>5}",
            "D", "iters", "leaf", "median ms", "p99 ms", "model ms", "tree ms", "calls", "rows", "GFLOP", "GFLOP/s", "% peak", "nodes"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let depths: Vec<u32> = if preset == "paper" && !full {
            vec![1, 2, 3]
        } else {
            vec![1, 2, 3, 4]
        };
        for &depth in &depths {
            for &iters in &[0u32, 10, 50, 100] {
                for &leaf in &[1u32, 4, 16] {
                    let config = PlannerConfig {
                        depth,
                        iterations: iters.max(1),
                        leaf_batch: leaf,
                        ..Default::default()
                    };
                    let heavy = preset == "paper" && depth >= 3;
                    let n = if heavy { reps.min(3) } else { reps };
                    let mut times = Vec::new();
                    let mut last = None;
                    for rep in 0..=n {
                        let mut search = EpisodeSearch::new(spec, config.clone(), rep as u64)?;
                        let obs = random_obs(&mut rng, spec.obs_dim);
                        eval.model.reset_counters();
                        let t = Instant::now();
                        // "0 iterations" is the root expansion alone (the planner's first iteration).
                        let d = decide(&mut eval, &mut search, &obs, None, Some(iters.max(1)), 1)?;
                        if rep > 0 {
                            times.push(t.elapsed().as_secs_f64());
                        }
                        last = Some((d, flops(&eval)));
                    }
                    let (d, f) = last.expect("at least one decision");
                    times.sort_by(|a, b| a.total_cmp(b));
                    let model_s = d.stats.model_time.as_secs_f64();
                    let c = &d.stats.model_calls;
                    let calls = c.code_probs.calls
                        + c.outcome_probs.calls
                        + c.decode_one.calls
                        + c.decode_two.calls;
                    let rows = c.code_probs.rows
                        + c.outcome_probs.rows
                        + c.decode_one.rows
                        + c.decode_two.rows;
                    println!(
                        "{depth:>2} {iters:>5} {leaf:>4} | {:>9.2} {:>9.2} | {:>8.2} {:>8.2} | {calls:>5} {rows:>7} {:>9.2} | {:>7.1} {:>6.0}% | {:>5}",
                        percentile(&times, 0.5) * 1e3,
                        percentile(&times, 0.99) * 1e3,
                        model_s * 1e3,
                        d.stats.tree_time.as_secs_f64() * 1e3,
                        f / 1e9,
                        f / model_s.max(1e-9) / 1e9,
                        f / model_s.max(1e-9) / 1e9 / peak * 100.0,
                        d.stats.nodes
                    );
                }
            }
        }

        println!("\nbudgets (depth 3, 100 iterations cap, leaf 1): fraction of decisions back within budget + 2 ms");
        for budget_ms in [20u64, 50, 100] {
            let config = PlannerConfig {
                depth: 3,
                ..Default::default()
            };
            let mut within = 0;
            let mut lat = Vec::new();
            let mut prebuild_cut = 0;
            let mut iters = Vec::new();
            let n = if preset == "paper" {
                budget_decisions.min(10)
            } else {
                budget_decisions
            };
            for rep in 0..n {
                let mut search = EpisodeSearch::new(spec, config.clone(), 1000 + rep as u64)?;
                let obs = random_obs(&mut rng, spec.obs_dim);
                let t = Instant::now();
                let d = decide(
                    &mut eval,
                    &mut search,
                    &obs,
                    Some(t + Duration::from_millis(budget_ms)),
                    None,
                    1,
                )?;
                let e = t.elapsed();
                lat.push(e.as_secs_f64());
                if e <= Duration::from_millis(budget_ms + 2) {
                    within += 1;
                }
                prebuild_cut += d.stats.prebuild_cut as usize;
                iters.push(d.stats.iterations as f64);
            }
            lat.sort_by(|a, b| a.total_cmp(b));
            println!(
                "  budget {budget_ms:>3} ms: {within}/{n} within +2 ms ({:.0} %), p50 {:.1} ms, p99 {:.1} ms, pre-construction cut in {prebuild_cut}, mean iterations {:.1}",
                100.0 * within as f64 / n as f64,
                percentile(&lat, 0.5) * 1e3,
                percentile(&lat, 0.99) * 1e3,
                iters.iter().sum::<f64>() / n as f64
            );
        }
    }
    Ok(())
}
