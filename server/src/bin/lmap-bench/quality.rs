//! `lmap-bench quality`: each cheaper configuration's decisions against the fp32 full-work reference.

use std::time::Instant;

use anyhow::Result;
use lmap_models::checkpoint::Checkpoint;
use lmap_models::inference::InferenceOptions;
use lmap_models::InferenceModel;
use lmap_planner::{decide, Decision, EpisodeSearch, Evaluator, PlannerConfig};
use lmap_server::model::ModelEvaluator;
use tch::Device;

use super::speedup::{steps, Lean};

pub(crate) fn quality_bench(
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
