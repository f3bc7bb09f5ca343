//! `lmap-bench`: planner benchmarks with the real model stack (random weights: the cost of a
//! decision does not depend on them, only on the shapes), one intra-op thread.
//!
//! `lmap-bench planner` — decision latency over depth × iterations × leaf parallelism for both
//! presets, FLOPs per decision from the actual batch shapes, achieved FLOP/s next to a plain
//! matrix product measured in the same run, and the fraction of decisions within budget + 2 ms.

use std::time::Duration;

use anyhow::Result;
use clap::{Parser, Subcommand};
use lmap_models::measure::matmul_gflops;
use lmap_planner::RequestKind;
use lmap_server::model::ModelEvaluator;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::Kind;

mod cpu;
mod planner;
mod quality;
mod speedup;

use planner::planner_bench;
use quality::quality_bench;
use speedup::{speedup_bench, Lean};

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
    /// Decision quality of each cheaper configuration against the fp32 full-work reference, on
    /// states recorded in a dataset, with a trained checkpoint.
    Quality {
        #[arg(long)]
        checkpoint: std::path::PathBuf,
        /// D4RL-format dataset whose observations are the recorded states.
        #[arg(long)]
        data: std::path::PathBuf,
        #[arg(long, default_value_t = 1000)]
        states: usize,
        #[arg(long, default_value_t = 3)]
        depth: u32,
        #[command(flatten)]
        lean: Lean,
    },
    /// The official planner's work done step by step cheaper, side by side in one run.
    Speedup {
        /// Model widths (the official model at 512 and at 128: 4 layers, K = 512, code 512).
        #[arg(long, value_delimiter = ',', default_value = "128,512")]
        widths: Vec<usize>,
        #[arg(long, value_delimiter = ',', default_value = "2,3,4")]
        depths: Vec<u32>,
        /// Timed decisions per configuration (fewer when one decision takes seconds).
        #[arg(long, default_value_t = 7)]
        reps: usize,
        /// Wall-clock cap per configuration, seconds (at least two decisions are timed).
        #[arg(long, default_value_t = 20.0)]
        max_seconds: f64,
        /// Only these configuration steps (1 = fp32 same work … 5 = budget-aware bf16,
        /// 6 = budget-aware fp32, 7 = the server default: budget-aware at the precision
        /// `precision = auto` picks), e.g. for profiling.
        #[arg(long, value_delimiter = ',')]
        only: Vec<usize>,
        #[command(flatten)]
        lean: Lean,
    },
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn matmul_peak(rows: i64, e: i64) -> f64 {
    matmul_gflops(rows, e, Kind::Float, Duration::from_millis(300))
}

/// FLOPs the model actually ran since its counters were reset (shared prefixes and merged rows
/// are not counted twice): token positions times the FLOPs of one position.
fn flops(eval: &ModelEvaluator) -> f64 {
    let c = eval.model.counters();
    c.prior_tokens as f64 * eval.flops_per_row(RequestKind::CodeProbs)
        + c.decoder_tokens as f64 * eval.flops_per_row(RequestKind::DecodeOne)
}

fn random_obs(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.5f32..1.5)).collect()
}

fn matmul_peak_bf16(rows: i64, e: i64) -> f64 {
    matmul_gflops(rows, e, Kind::BFloat16, Duration::from_millis(300))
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
        Command::Quality {
            checkpoint,
            data,
            states,
            depth,
            lean,
        } => quality_bench(&checkpoint, &data, states, depth, lean),
        Command::Speedup {
            widths,
            depths,
            reps,
            max_seconds,
            only,
            lean,
        } => speedup_bench(&widths, &depths, reps, max_seconds, &only, lean),
    }
}
