//! `lmap-bench`: planner benchmarks with the real model stack (random weights: the cost of a
//! decision does not depend on them, only on the shapes), one intra-op thread.
//!
//! `lmap-bench planner` — decision latency over depth × iterations × leaf parallelism for both
//! presets, FLOPs per decision from the actual batch shapes, achieved FLOP/s next to a plain
//! matrix product measured in the same run, and the fraction of decisions within budget + 2 ms.

use std::time::{Duration, Instant};

use anyhow::Result;
use clap::{Parser, Subcommand};
use lmap_models::checkpoint::Checkpoint;
use lmap_models::config::{EnvConfig, ModelConfig, TokenShape};
use lmap_models::dataset::Normalizer;
use lmap_models::vqvae::VqLossConfig;
use lmap_models::{InferenceModel, Manifest};
use lmap_server::model::ModelEvaluator;
use lmap_server::planner::{
    decide, Decision, EpisodeSearch, Evaluator, PlannerConfig, RequestKind,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

#[derive(Parser)]
#[command(
    name = "lmap-bench",
    about = "Planner benchmarks with the real model stack"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Decision latency grid, FLOP/s, and budget adherence.
    Planner {
        /// Presets to run (cpu, paper).
        #[arg(long, value_delimiter = ',', default_value = "cpu,paper")]
        presets: Vec<String>,
        /// Decisions timed per configuration (after one warm-up).
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Also run depth 4 with the paper preset (about 20 s per decision).
        #[arg(long)]
        full: bool,
        /// Decisions per time budget.
        #[arg(long, default_value_t = 40)]
        budget_decisions: usize,
    },
}

/// Hopper shapes (O = 11, A = 3, L = 3, T = 2), as the official latency reference used.
pub fn hopper_manifest(model: ModelConfig) -> Manifest {
    let shape = TokenShape {
        obs_dim: 11,
        act_dim: 3,
        macro_len: 3,
        tokens_per_window: 2,
    };
    let norm = Normalizer {
        obs_mean: vec![0.0; 11],
        obs_std: vec![1.0; 11],
        act_mean: vec![0.0; 3],
        act_std: vec![1.0; 3],
        return_mean: 0.0,
        return_std: 1.0,
    };
    let env =
        EnvConfig::for_env("lmap/HopperModNoise-v0").expect("hopper has a data configuration");
    Manifest::new(env, shape, model, VqLossConfig::default(), norm)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// GFLOP/s of a plain [rows, E] × [E, 4E] product (the largest matmul of a block).
fn matmul_peak(rows: i64, e: i64) -> f64 {
    let a = Tensor::randn([rows, e], (Kind::Float, Device::Cpu));
    let b = Tensor::randn([e, 4 * e], (Kind::Float, Device::Cpu));
    let _ = a.matmul(&b);
    let mut best = f64::INFINITY;
    let start = Instant::now();
    while start.elapsed() < Duration::from_millis(300) {
        let t = Instant::now();
        let _ = a.matmul(&b);
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (rows * e * 4 * e) as f64 / best / 1e9
}

fn flops(eval: &ModelEvaluator, d: &Decision) -> f64 {
    let c = &d.stats.model_calls;
    c.code_probs.rows as f64 * eval.flops_per_row(RequestKind::CodeProbs)
        + c.outcome_probs.rows as f64 * eval.flops_per_row(RequestKind::OutcomeProbs)
        + c.decode_one.rows as f64 * eval.flops_per_row(RequestKind::DecodeOne)
        + c.decode_two.rows as f64 * eval.flops_per_row(RequestKind::DecodeTwo)
}

fn random_obs(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.5f32..1.5)).collect()
}

fn planner_bench(
    presets: &[String],
    reps: usize,
    full: bool,
    budget_decisions: usize,
) -> Result<()> {
    println!(
        "lmap-bench planner: random-weight models, hopper shapes (O=11, A=3, L=3), 1 thread, fp32"
    );
    println!("paper planner settings (M=16, λ=0.5, N=4, B=4, μ=0.5), cold trees (a fresh search per decision)");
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
                        let t = Instant::now();
                        // "0 iterations" is the root expansion alone (the planner's first iteration).
                        let d = decide(&mut eval, &mut search, &obs, None, Some(iters.max(1)), 1)?;
                        if rep > 0 {
                            times.push(t.elapsed().as_secs_f64());
                        }
                        last = Some(d);
                    }
                    let d = last.expect("at least one decision");
                    times.sort_by(|a, b| a.total_cmp(b));
                    let f = flops(&eval, &d);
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
            let mut reduced = 0;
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
                reduced += d.stats.depth_reduced as usize;
                iters.push(d.stats.iterations as f64);
            }
            lat.sort_by(|a, b| a.total_cmp(b));
            println!(
                "  budget {budget_ms:>3} ms: {within}/{n} within +2 ms ({:.0} %), p50 {:.1} ms, p99 {:.1} ms, depth reduced in {reduced}, mean iterations {:.1}",
                100.0 * within as f64 / n as f64,
                percentile(&lat, 0.5) * 1e3,
                percentile(&lat, 0.99) * 1e3,
                iters.iter().sum::<f64>() / n as f64
            );
        }
    }
    Ok(())
}

fn main() -> Result<()> {
    lmap_models::set_threads(1);
    tch::manual_seed(0);
    match Cli::parse().command {
        Command::Planner {
            presets,
            reps,
            full,
            budget_decisions,
        } => planner_bench(&presets, reps, full, budget_decisions),
    }
}
