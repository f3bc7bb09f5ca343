//! `lmap-bench speedup`: the official planner's decision, step by step cheaper, side by side in one run.

use std::time::Instant;

use anyhow::Result;
use lmap_models::checkpoint::Checkpoint;
use lmap_models::config::ModelConfig;
use lmap_models::inference::{InferenceOptions, Precision};
use lmap_models::measure::hopper_manifest;
use lmap_models::precision::{resolve, PrecisionSetting};
use lmap_models::transformer::block_flops_per_token;
use lmap_models::InferenceModel;
use lmap_planner::{decide, Compat, EpisodeSearch, Evaluator, PlannerConfig};
use lmap_server::model::ModelEvaluator;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::Device;

use super::cpu::{official_latency, official_reference, CpuId};
use super::{matmul_peak, matmul_peak_bf16, percentile, random_obs};

/// The official model at a width: 4 layers each, 4 heads, K = 512, code dimension 512.
pub(crate) fn official_model(width: usize) -> ModelConfig {
    ModelConfig {
        width,
        code_dim: 512,
        ..ModelConfig::paper()
    }
}

pub(crate) struct Step {
    pub(crate) name: &'static str,
    pub(crate) options: InferenceOptions,
    pub(crate) planner: PlannerConfig,
}

/// The budget-aware step's planner settings.
#[derive(clap::Args, Debug, Clone, Copy)]
pub(crate) struct Lean {
    /// Budget-aware step: levels pre-constructed before the search expands online.
    #[arg(long, default_value_t = 2)]
    prebuild: u32,
    /// Budget-aware step: leaves selected per round of iterations.
    #[arg(long, default_value_t = 32)]
    leaf_batch: u32,
}

pub(crate) fn steps(depth: u32, lean: Lean) -> Vec<Step> {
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
            planner: lean.clone(),
        },
        Step {
            name: "budget-aware, fp32",
            options: merged,
            planner: lean,
        },
    ]
}

/// The server's defaults: the budget-aware step at the precision `precision = auto` resolves to.
pub(crate) fn server_default(depth: u32, lean: Lean, precision: Precision) -> Step {
    let budget_aware = steps(depth, lean)
        .pop()
        .expect("the budget-aware fp32 step");
    Step {
        name: match precision {
            Precision::F32 => "server default: auto=f32",
            Precision::Bf16 => "server default: auto=bf16",
        },
        options: InferenceOptions {
            precision,
            ..budget_aware.options
        },
        planner: budget_aware.planner,
    }
}

/// Untimed decisions of each configuration before the timed ones (fewer when they take long).
const WARM_UPS: u32 = 3;

/// Step number of [`server_default`] (after the [`steps`]), for `--only`.
const SERVER_DEFAULT: usize = 7;

pub(crate) fn speedup_bench(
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
        // The server's resolution of `precision = auto`, on this model's shapes and this thread.
        let auto = if only.is_empty() || only.contains(&SERVER_DEFAULT) {
            let ckpt = Checkpoint::untrained(hopper_manifest(model.clone()), Device::Cpu)?;
            let (_, r) = resolve(
                PrecisionSetting::Auto,
                cpu.bf16,
                ckpt,
                InferenceOptions::default(),
            )?;
            Some(r)
        } else {
            None
        };
        let peak32 = matmul_peak(512, width as i64);
        let peak16 = matmul_peak_bf16(512, width as i64);
        let e = width as f64;
        let prior_tok =
            block_flops_per_token(model.prior_layers, width) + 2.0 * e * model.codebook_size as f64;
        let dec_tok = block_flops_per_token(model.decoder_layers, width)
            + 2.0 * (11.0 + model.code_dim as f64) * e
            + 2.0 * e * 22.0;
        println!("\n== width {width} (4 layers, K 512): matmul peak fp32 {peak32:.0} GFLOP/s, bf16 {peak16:.0} GFLOP/s ([512×{width}]×[{width}×{}])", 4 * width);
        if let Some(r) = &auto {
            println!(
                "server default precision (auto): {} — {}",
                r.precision.name(),
                r.reason
            );
        }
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
            let mut rows = steps(depth, lean);
            debug_assert_eq!(rows.len() + 1, SERVER_DEFAULT);
            if let Some(r) = &auto {
                rows.push(server_default(depth, lean, r.precision));
            }
            for (i, step) in rows.into_iter().enumerate() {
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
                // Untimed warm-up: a new model's first decisions grow its buffers and the heap (with
                // one warm-up decision, the first of two identical configurations timed 24–31 %
                // slower at width 128). Up to 3 decisions within half a second; none once a decision
                // takes seconds.
                let (mut warm_ups, mut warm_up_s) = (0, 0.0);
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
                    if warm_ups < WARM_UPS && warm_up_s < 0.5 && secs < 2.0 {
                        warm_ups += 1;
                        warm_up_s += secs;
                        continue;
                    }
                    warm_ups = WARM_UPS;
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
