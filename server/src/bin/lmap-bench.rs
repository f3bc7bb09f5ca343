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
use lmap_models::config::ModelConfig;
use lmap_models::inference::{InferenceOptions, Precision};
use lmap_models::measure::{hopper_manifest, matmul_gflops};
use lmap_models::transformer::block_flops_per_token;
use lmap_models::InferenceModel;
use lmap_planner::{
    decide, Compat, Decision, EpisodeSearch, Evaluator, PlannerConfig, RequestKind,
};
use lmap_server::model::ModelEvaluator;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind};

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
        /// Only these configuration steps (1 = fp32 same work … 5 = budget-aware), e.g. for profiling.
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

/// The CPU this runs on: `/proc/cpuinfo`'s model name and its AMX / AVX-512 flags.
#[derive(Debug, Clone, Default)]
struct CpuId {
    model: String,
    amx_bf16: bool,
    avx512_bf16: bool,
    avx512f: bool,
}

impl CpuId {
    fn read() -> CpuId {
        let text = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let field = |name: &str| {
            text.lines()
                .find(|l| l.starts_with(name))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
                .unwrap_or_default()
        };
        let flags = field("flags");
        let has = |f: &str| flags.split_whitespace().any(|x| x == f);
        CpuId {
            model: field("model name"),
            amx_bf16: has("amx_bf16"),
            avx512_bf16: has("avx512_bf16"),
            avx512f: has("avx512f"),
        }
    }

    fn describe(&self) -> String {
        let mut flags = Vec::new();
        for (on, name) in [
            (self.amx_bf16, "amx_bf16"),
            (self.avx512_bf16, "avx512_bf16"),
            (self.avx512f, "avx512f"),
        ] {
            if on {
                flags.push(name);
            }
        }
        let flags = if flags.is_empty() {
            "no AVX-512".to_string()
        } else {
            flags.join(" ")
        };
        format!("{} ({flags})", self.model)
    }
}

/// The official planner's median decision latency measured on one CPU (docs/official-reference.md).
struct OfficialReference {
    /// How the docs name the CPU.
    cpu: &'static str,
    /// Whether a CPU is the one it was measured on.
    matches: fn(&CpuId) -> bool,
    /// Seconds by (width, depth).
    latency: &'static [((usize, u32), f64)],
}

const OFFICIAL_REFERENCES: [OfficialReference; 2] = [
    OfficialReference {
        cpu: "Intel Xeon with AVX-512 and AMX",
        matches: |c| c.amx_bf16,
        latency: &[
            ((512, 2), 0.590),
            ((512, 3), 3.893),
            ((512, 4), 31.90),
            ((128, 2), 0.079),
            ((128, 3), 0.425),
            ((128, 4), 3.926),
        ],
    },
    OfficialReference {
        cpu: "Intel(R) Xeon(R) Processor @ 2.00GHz, AVX-512F, no AMX",
        matches: |c| {
            c.model == "Intel(R) Xeon(R) Processor @ 2.00GHz" && !c.amx_bf16 && !c.avx512_bf16
        },
        latency: &[
            ((128, 2), 0.192),
            ((128, 3), 0.870),
            ((128, 4), 6.64),
            ((512, 3), 5.28),
        ],
    },
];

/// The reference measured on this CPU, if there is one.
fn official_reference(cpu: &CpuId) -> Option<&'static OfficialReference> {
    OFFICIAL_REFERENCES.iter().find(|r| (r.matches)(cpu))
}

/// Median decision latency of the official planner on this CPU, seconds, by (width, depth).
fn official_latency(
    reference: Option<&OfficialReference>,
    width: usize,
    depth: u32,
) -> Option<f64> {
    reference?
        .latency
        .iter()
        .find(|(k, _)| *k == (width, depth))
        .map(|(_, s)| *s)
}

/// The official model at a width: 4 layers each, 4 heads, K = 512, code dimension 512.
fn official_model(width: usize) -> ModelConfig {
    ModelConfig {
        width,
        code_dim: 512,
        ..ModelConfig::paper()
    }
}

struct Step {
    name: &'static str,
    options: InferenceOptions,
    planner: PlannerConfig,
}

/// The budget-aware step's planner settings.
#[derive(clap::Args, Debug, Clone, Copy)]
struct Lean {
    /// Budget-aware step: levels pre-constructed before the search expands online.
    #[arg(long, default_value_t = 2)]
    prebuild: u32,
    /// Budget-aware step: leaves selected per round of iterations.
    #[arg(long, default_value_t = 32)]
    leaf_batch: u32,
}

fn steps(depth: u32, lean: Lean) -> Vec<Step> {
    let official = PlannerConfig {
        depth,
        compat: Compat::Official,
        ..Default::default()
    };
    let full = InferenceOptions::full_work();
    let shared = InferenceOptions {
        share_prefixes: true,
        ..full
    };
    let merged = InferenceOptions {
        merge_duplicates: true,
        ..shared
    };
    let bf16 = InferenceOptions {
        precision: Precision::Bf16,
        ..merged
    };
    // Budget-aware: pre-construct the first levels, let 100 iterations expand the rest online.
    let lean = PlannerConfig {
        depth,
        prebuild_depth: lean.prebuild,
        leaf_batch: lean.leaf_batch,
        ..Default::default()
    };
    vec![
        Step {
            name: "fp32, same work",
            options: full,
            planner: official.clone(),
        },
        Step {
            name: "+ shared prefixes",
            options: shared,
            planner: official.clone(),
        },
        Step {
            name: "+ duplicate merging",
            options: merged,
            planner: official.clone(),
        },
        Step {
            name: "+ bf16",
            options: bf16,
            planner: official,
        },
        Step {
            name: "+ budget-aware expansion",
            options: bf16,
            planner: lean,
        },
    ]
}

fn speedup_bench(
    widths: &[usize],
    depths: &[u32],
    reps: usize,
    max_seconds: f64,
    only: &[usize],
    lean: Lean,
) -> Result<()> {
    println!("lmap-bench speedup: the official planner's decision, step by step cheaper (one run, 1 thread)");
    println!("official settings M=16 λ=0.5 N=4 B=4 μ=0.5, 100 iterations, cold trees, random-init hopper models");
    let cpu = CpuId::read();
    let reference = official_reference(&cpu);
    println!("cpu: {}", cpu.describe());
    match reference {
        Some(r) => println!(
            "official latency: docs/official-reference.md, measured on {} (torch 2.13, 1 thread)",
            r.cpu
        ),
        None => println!(
            "official latency: no reference for this CPU in docs/official-reference.md (the × official column is empty)"
        ),
    }
    for &width in widths {
        let model = official_model(width);
        let peak32 = matmul_peak(512, width as i64);
        let peak16 = matmul_peak_bf16(512, width as i64);
        let e = width as f64;
        let prior_tok =
            block_flops_per_token(model.prior_layers, width) + 2.0 * e * model.codebook_size as f64;
        let dec_tok = block_flops_per_token(model.decoder_layers, width)
            + 2.0 * (11.0 + model.code_dim as f64) * e
            + 2.0 * e * 22.0;
        println!("\n== width {width} (4 layers, K 512): matmul peak fp32 {peak32:.0} GFLOP/s, bf16 {peak16:.0} GFLOP/s ([512×{width}]×[{width}×{}])", 4 * width);
        println!(
            "{:>2} {:<26} | {:>8} {:>8} {:>8} | {:>8} {:>9} {:>7} {:>6} | {:>9} {:>9} | {:>7}",
            "D",
            "configuration",
            "prior",
            "decoder",
            "GFLOP",
            "GFLOP/s",
            "% peak",
            "rows",
            "calls",
            "median ms",
            "p99 ms",
            "× official"
        );
        for &depth in depths {
            for (i, step) in steps(depth, lean).into_iter().enumerate() {
                if !only.is_empty() && !only.contains(&(i + 1)) {
                    continue;
                }
                let ckpt = Checkpoint::untrained(hopper_manifest(model.clone()), Device::Cpu)?;
                let mut eval =
                    ModelEvaluator::new(InferenceModel::with_options(ckpt, step.options));
                let spec = eval.spec();
                let mut rng = ChaCha8Rng::seed_from_u64(11);
                let mut times = Vec::new();
                let mut work = Vec::new();
                let mut model_s = Vec::new();
                let started = Instant::now();
                let mut rep = 0u64;
                let mut warmed = false;
                while times.len() < reps
                    && (times.len() < 2 || started.elapsed().as_secs_f64() < max_seconds)
                {
                    let mut search = EpisodeSearch::new(spec, step.planner.clone(), rep)?;
                    rep += 1;
                    let obs = random_obs(&mut rng, spec.obs_dim);
                    eval.model.reset_counters();
                    let t = Instant::now();
                    let d = decide(&mut eval, &mut search, &obs, None, None, 1)?;
                    let secs = t.elapsed().as_secs_f64();
                    // One untimed warm-up unless a decision takes seconds anyway.
                    if !warmed && secs < 2.0 {
                        warmed = true;
                        continue;
                    }
                    warmed = true;
                    times.push(secs);
                    let c = &d.stats.model_calls;
                    work.push((
                        eval.model.counters(),
                        c.decode_two.rows + c.decode_one.rows,
                        c.code_probs.calls
                            + c.outcome_probs.calls
                            + c.decode_one.calls
                            + c.decode_two.calls,
                    ));
                    model_s.push(d.stats.model_time.as_secs_f64());
                }
                times.sort_by(|a, b| a.total_cmp(b));
                let n = work.len() as f64;
                let prior = work.iter().map(|w| w.0.prior_tokens as f64).sum::<f64>() / n;
                let dec = work.iter().map(|w| w.0.decoder_tokens as f64).sum::<f64>() / n;
                let rows = work.iter().map(|w| w.1 as f64).sum::<f64>() / n;
                let calls = work.iter().map(|w| w.2 as f64).sum::<f64>() / n;
                let flop = prior * prior_tok + dec * dec_tok;
                let ms = model_s.iter().sum::<f64>() / n;
                let peak = if step.options.precision == Precision::Bf16 {
                    peak16
                } else {
                    peak32
                };
                let median = percentile(&times, 0.5);
                let ratio = official_latency(reference, width, depth)
                    .map(|o| format!("{:>6.1}×", o / median))
                    .unwrap_or_else(|| "-".into());
                println!(
                    "{depth:>2} {:<26} | {prior:>8.0} {dec:>8.0} {:>8.2} | {:>8.1} {:>8.0}% {rows:>7.0} {calls:>6.0} | {:>9.1} {:>9.1} | {ratio:>7}",
                    step.name,
                    flop / 1e9,
                    flop / ms / 1e9,
                    flop / ms / 1e9 / peak * 100.0,
                    median * 1e3,
                    percentile(&times, 0.99) * 1e3,
                );
            }
        }
    }
    Ok(())
}

fn quality_bench(
    dir: &std::path::Path,
    data: &std::path::Path,
    n: usize,
    depth: u32,
    lean: Lean,
) -> Result<()> {
    let manifest = lmap_models::checkpoint::read_manifest(dir)?;
    let raw = lmap_models::RawDataset::read_hdf5(data, manifest.env.max_path_length)?;
    let o = raw.obs_dim;
    anyhow::ensure!(
        o == manifest.shape.obs_dim,
        "--data: observations have {o} dimensions, the checkpoint {}",
        manifest.shape.obs_dim
    );
    let stride = (raw.len() / n.max(1)).max(1);
    let states: Vec<Vec<f32>> = (0..n.min(raw.len()))
        .map(|i| {
            manifest
                .normalization
                .normalize_obs(&raw.observations[i * stride * o..(i * stride + 1) * o])
        })
        .collect();
    println!("lmap-bench quality: {} recorded states of {} (every {stride}th step), checkpoint {}, depth {depth}, 100 iterations", states.len(), data.display(), dir.display());
    let run = |options: InferenceOptions,
               planner: &PlannerConfig,
               seed_base: u64|
     -> Result<(Vec<Decision>, f64)> {
        let mut eval = ModelEvaluator::new(InferenceModel::with_options(
            Checkpoint::load(dir, Device::Cpu)?,
            options,
        ));
        let spec = eval.spec();
        let t = Instant::now();
        let mut out = Vec::new();
        for (i, s) in states.iter().enumerate() {
            let mut search = EpisodeSearch::new(spec, planner.clone(), seed_base + i as u64)?;
            out.push(decide(&mut eval, &mut search, s, None, None, 1)?);
        }
        Ok((out, t.elapsed().as_secs_f64() / states.len() as f64))
    };
    let configs = steps(depth, lean);
    let (reference, ref_s) = run(configs[0].options, &configs[0].planner, 0)?;
    let agree = |a: &[Decision], b: &[Decision]| -> (f64, f64, f64) {
        let same =
            a.iter().zip(b).filter(|(x, y)| x.code == y.code).count() as f64 / a.len() as f64;
        let dist = a
            .iter()
            .zip(b)
            .map(|(x, y)| {
                x.action
                    .iter()
                    .zip(&y.action)
                    .map(|(p, q)| (p - q).powi(2))
                    .sum::<f32>()
                    .sqrt() as f64
            })
            .sum::<f64>()
            / a.len() as f64;
        let ret = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x.expected_return - y.expected_return).abs() as f64)
            .sum::<f64>()
            / a.len() as f64;
        (same, dist, ret)
    };
    let (other_seed, _) = run(configs[0].options, &configs[0].planner, 1_000_000)?;
    let (same, dist, ret) = agree(&reference, &other_seed);
    println!(
        "{:<28} | {:>10} | {:>14} | {:>14} | {:>10}",
        "configuration", "same code", "|Δ action| L2", "|Δ E[return]|", "ms/decision"
    );
    println!(
        "{:<28} | {:>9.1}% | {:>14.4} | {:>14.4} | {:>10.1}",
        "fp32 full work, other seed",
        same * 100.0,
        dist,
        ret,
        ref_s * 1e3
    );
    for step in &configs[1..] {
        let (d, secs) = run(step.options, &step.planner, 0)?;
        let (same, dist, ret) = agree(&reference, &d);
        println!(
            "{:<28} | {:>9.1}% | {:>14.4} | {:>14.4} | {:>10.1}",
            step.name,
            same * 100.0,
            dist,
            ret,
            secs * 1e3
        );
    }

    // Decoded values of the same rows with and without each option.
    let rows: Vec<(Vec<f32>, u32)> = states
        .iter()
        .zip(&reference)
        .map(|(s, d)| (s.clone(), d.code))
        .collect();
    let flat: Vec<f32> = rows.iter().flat_map(|r| r.0.clone()).collect();
    let codes: Vec<u32> = rows.iter().map(|r| r.1).collect();
    let outcomes: Vec<u32> = codes
        .iter()
        .map(|c| (c + 1) % manifest.model.codebook_size as u32)
        .collect();
    let decode = |options: InferenceOptions| -> Result<lmap_models::DecodedBatch> {
        let m = InferenceModel::with_options(Checkpoint::load(dir, Device::Cpu)?, options);
        Ok(m.decode(&flat, &codes, Some(&outcomes))?)
    };
    let base = decode(configs[0].options)?;
    for step in &configs[1..4] {
        let d = decode(step.options)?;
        let worst = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        };
        println!(
            "decoded values, {:<22}: max |Δ R̂0| {:.2e}, max |Δ R̂1| {:.2e}, max |Δ ŝ1| {:.2e}, max |Δ macro| {:.2e}",
            step.name,
            worst(&base.r0, &d.r0),
            worst(&base.r1, &d.r1),
            worst(&base.s1, &d.s1),
            worst(&base.macro0, &d.macro0)
        );
    }
    Ok(())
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
