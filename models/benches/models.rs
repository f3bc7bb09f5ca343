//! Model benchmark: training tokens/s and batched inference latency of the prior and decoder for
//! both presets, with the achieved GFLOP/s next to a plain matrix product of the model's dominant
//! shape measured in the same run. `cargo bench -p lmap-models --bench models [-- --quick]`.

use std::time::Instant;

use lmap_models::checkpoint::{new_prior, new_vqvae, Checkpoint};
use lmap_models::config::ModelConfig;
use lmap_models::sgemm::{self, Kernel};
use lmap_models::train::{AdamW, TrainConfig};
use lmap_models::transformer::block_flops_per_token;
use lmap_models::InferenceModel;
use tch::{Device, Kind, Tensor};

/// Median seconds of `f` over enough calls to fill ~`budget` seconds (at least 3).
fn time_it(budget: f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut samples = Vec::new();
    let start = Instant::now();
    while samples.len() < 3 || (start.elapsed().as_secs_f64() < budget && samples.len() < 200) {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64());
    }
    samples.sort_by(|a, b| a.partial_cmp(b).unwrap());
    samples[samples.len() / 2]
}

fn matmul_peak(rows: i64, e: i64, budget: f64) -> f64 {
    lmap_models::measure::matmul_gflops(
        rows,
        e,
        Kind::Float,
        std::time::Duration::from_secs_f64(budget),
    )
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let budget = if quick { 0.2 } else { 1.0 };
    lmap_models::set_threads(1);
    lmap_models::retain_freed_memory();
    let process_kernel = sgemm::init().unwrap_or_else(|e| panic!("{e}"));
    tch::manual_seed(0);
    println!("lmap-models benchmark, 1 intra-op thread, fp32, hopper shapes (O=11, A=3, L=3)");
    println!("{}", sgemm::describe());
    for (m, n, k) in [(1024, 512, 128), (1024, 128, 512)] {
        let mut gflops = Vec::new();
        for kernel in [Kernel::Mkl, Kernel::Gemm] {
            sgemm::set_kernel(kernel);
            let a = Tensor::randn([m, k], (Kind::Float, Device::Cpu));
            let b = Tensor::randn([k, n], (Kind::Float, Device::Cpu));
            let t = time_it(budget / 2.0, || {
                let _ = a.matmul(&b);
            });
            gflops.push(2.0 * (m * n * k) as f64 / t / 1e9);
        }
        println!(
            "matmul [{m}×{k}]·[{k}×{n}] through libtorch: sgemm mkl {:.0} GFLOP/s, gemm {:.0} GFLOP/s ({:.2}×)",
            gflops[0], gflops[1], gflops[1] / gflops[0]
        );
    }
    sgemm::set_kernel(process_kernel);
    for preset in ["cpu", "paper"] {
        let model = ModelConfig::preset(preset).expect("preset");
        let m = lmap_models::measure::hopper_manifest(model.clone());
        let (e, k) = (model.width as f64, model.codebook_size as f64);
        let (vq_vs, vqvae) = new_vqvae(&m, Device::Cpu);
        let (prior_vs, prior) = new_prior(&m, Device::Cpu);
        let count = |vs: &tch::nn::VarStore| {
            vs.trainable_variables()
                .iter()
                .map(|t| t.numel())
                .sum::<usize>()
        };
        println!(
            "\n== preset {preset}: width {} heads {} layers {}/{}/{} K {} code {}; parameters vqvae {} prior {}",
            model.width, model.heads, model.encoder_layers, model.decoder_layers, model.prior_layers, model.codebook_size,
            model.code_dim, count(&vq_vs), count(&prior_vs)
        );

        // Training throughput (random tokens; the cost does not depend on their values).
        let batch = if quick { 128 } else { 512 };
        let shape = m.shape;
        let tokens = Tensor::randn(
            [batch, 2, shape.token_dim() as i64],
            (Kind::Float, Device::Cpu),
        );
        let terminal = Tensor::zeros([batch, 2], (Kind::Float, Device::Cpu));
        let cfg = TrainConfig::default();
        let mut vq_train = vqvae;
        let mut opt = AdamW::new(&vq_vs);
        let codes = Tensor::randint(
            model.codebook_size as i64,
            [batch, 2],
            (Kind::Int64, Device::Cpu),
        );
        let states = Tensor::randn([batch, 11], (Kind::Float, Device::Cpu));
        let mut popt = AdamW::new(&prior_vs);
        // One step of each model on each fp32 matrix-product kernel, side by side
        // (`lmap_models::sgemm`); the process's own choice is restored after.
        let tok = (batch * 2) as f64;
        let mut step_ms = Vec::new();
        for kernel in [Kernel::Mkl, Kernel::Gemm] {
            sgemm::set_kernel(kernel);
            let vq_step = time_it(budget * 2.0, || {
                let l = vq_train.losses(&tokens, &terminal, &m.loss, true);
                opt.zero_grad();
                l.total.backward();
                opt.clip_and_step(&cfg);
            });
            let prior_step = time_it(budget * 2.0, || {
                let l = prior.loss(&codes, &states, true);
                popt.zero_grad();
                l.backward();
                popt.clip_and_step(&cfg);
            });
            println!(
                "training (batch {batch} windows × 2 tokens), sgemm {}: vqvae {:.0} tokens/s ({:.1} ms/step), prior {:.0} tokens/s ({:.1} ms/step)",
                kernel.name(), tok / vq_step, vq_step * 1e3, tok / prior_step, prior_step * 1e3
            );
            step_ms.push((vq_step, prior_step));
        }
        println!(
            "training step, sgemm mkl / gemm: vqvae {:.2}×, prior {:.2}× (this process uses {})",
            step_ms[0].0 / step_ms[1].0,
            step_ms[0].1 / step_ms[1].1,
            process_kernel.name()
        );
        sgemm::set_kernel(process_kernel);

        // The two training kernels lmap writes itself, each beside libtorch's own on the same
        // shapes (the step's dropout masks and attention; `transformer::dropout` says why).
        let heads = model.heads as i64;
        let activations = Tensor::randn([batch, 2, model.width as i64], (Kind::Float, Device::Cpu));
        let p = model.dropout;
        let mask_torch = time_it(budget, || {
            let _ = activations.dropout(p, true);
        });
        let mask_ours = time_it(budget, || {
            let _ = lmap_models::transformer::dropout(&activations, p, true);
        });
        let qkv = || {
            Tensor::randn(
                [batch, heads, 2, model.width as i64 / heads],
                (Kind::Float, Device::Cpu),
            )
            .set_requires_grad(true)
        };
        let (q, key, v) = (qkv(), qkv(), qkv());
        let attention_torch = time_it(budget, || {
            Tensor::scaled_dot_product_attention::<Tensor>(
                &q, &key, &v, None, p, true, None, false,
            )
            .sum(Kind::Float)
            .backward();
        });
        let attention_ours = time_it(budget, || {
            lmap_models::transformer::causal_attention(&q, &key, &v, p, true)
                .sum(Kind::Float)
                .backward();
        });
        println!(
            "training kernels, libtorch's / lmap's: dropout {:.0} / {:.0} µs ({:.1}×), attention with dropout, forward and backward {:.0} / {:.0} µs ({:.1}×)",
            mask_torch * 1e6, mask_ours * 1e6, mask_torch / mask_ours,
            attention_torch * 1e6, attention_ours * 1e6, attention_torch / attention_ours
        );

        let ckpt = Checkpoint {
            dir: "bench".into(),
            manifest: m.clone(),
            vqvae_vs: vq_vs,
            vqvae: vq_train,
            prior_vs,
            prior,
            heads: Vec::new(),
        };
        // Every row computed (no prefix sharing, no merging): the model's own cost per row.
        let mut inf = InferenceModel::with_options(
            ckpt,
            lmap_models::inference::InferenceOptions::full_work(),
        );
        println!(
            "{:>6} | {:>28} | {:>28} | {:>28} | {:>12}",
            "batch",
            "prior p(z|s) [b×1]",
            "prior p(z'|z,s) [b×2]",
            "decoder (s,z,z') [b×2]",
            "matmul peak"
        );
        println!(
            "{:>6} | {:>28} | {:>28} | {:>28} | {:>12}",
            "", "ms    GFLOP/s", "ms    GFLOP/s", "ms    GFLOP/s", "GFLOP/s"
        );
        let layers = |l: usize| block_flops_per_token(l, model.width);
        for &b in &[1usize, 16, 64, 256, 1024] {
            let states: Vec<f32> = (0..b * 11)
                .map(|i| ((i * 7919) % 13) as f32 / 6.0 - 1.0)
                .collect();
            let zs: Vec<u32> = (0..b).map(|i| (i % model.codebook_size) as u32).collect();
            let zs2: Vec<u32> = (0..b)
                .map(|i| ((i * 31 + 7) % model.codebook_size) as u32)
                .collect();
            let t1 = time_it(budget, || {
                inf.code_probs(&states).expect("code_probs");
            });
            let t2 = time_it(budget, || {
                inf.outcome_probs(&states, &zs).expect("outcome_probs");
            });
            let t3 = time_it(budget, || {
                inf.decode(&states, &zs, Some(&zs2)).expect("decode");
            });
            let bf = b as f64;
            // Per token: blocks + head (E·K) for the prior; mixing ((O + code)·E) + blocks + predict for the decoder.
            let f1 = bf * (layers(model.prior_layers) + 2.0 * e * k);
            let f2 = 2.0 * bf * (layers(model.prior_layers) + 2.0 * e * k);
            let f3 = 2.0
                * bf
                * (layers(model.decoder_layers)
                    + 2.0 * (11.0 + model.code_dim as f64) * e
                    + 2.0 * e * 22.0);
            let peak = matmul_peak((2 * b) as i64, model.width as i64, budget / 2.0);
            println!(
                "{b:>6} | {:>9.3} {:>10.1}      | {:>9.3} {:>10.1}      | {:>9.3} {:>10.1}      | {:>10.1}",
                t1 * 1e3, f1 / t1 / 1e9, t2 * 1e3, f2 / t2 / 1e9, t3 * 1e3, f3 / t3 / 1e9, peak
            );
        }

        // The engine's products go through the same sgemm_: decoder batches on each kernel.
        for b in [1usize, 16, 256] {
            let states: Vec<f32> = (0..b * 11)
                .map(|i| ((i * 7919) % 13) as f32 / 6.0 - 1.0)
                .collect();
            let zs: Vec<u32> = (0..b).map(|i| (i % model.codebook_size) as u32).collect();
            let mut ms = Vec::new();
            for kernel in [Kernel::Mkl, Kernel::Gemm] {
                // Packed for each kernel: the engine lays its f32 weights out for the kernel.
                sgemm::set_kernel(kernel);
                inf.repack();
                ms.push(
                    1e3 * time_it(budget, || {
                        inf.decode(&states, &zs, Some(&zs)).expect("decode");
                    }),
                );
            }
            sgemm::set_kernel(process_kernel);
            inf.repack();
            println!(
                "decoder (s,z,z') at batch {b}, sgemm mkl / gemm: {:.3} / {:.3} ms ({:.2}×)",
                ms[0],
                ms[1],
                ms[0] / ms[1]
            );
        }

        // The official planner's depth-3 pre-construction shapes (reference/official-latency.md):
        // per level a prior call at length 1 and 2 and a decoder call, batches growing 8× per level.
        let levels: [(usize, usize, usize); 3] = [(1, 16, 64), (32, 128, 512), (256, 1024, 4096)];
        let mut total = 0.0;
        for (p1, p2, d) in levels {
            let s1: Vec<f32> = vec![0.1; p1 * 11];
            let s2: Vec<f32> = vec![0.1; p2 * 11];
            let sd: Vec<f32> = vec![0.1; d * 11];
            let z2: Vec<u32> = (0..p2).map(|i| (i % model.codebook_size) as u32).collect();
            let zd: Vec<u32> = (0..d).map(|i| (i % model.codebook_size) as u32).collect();
            total += time_it(budget / 2.0, || {
                inf.code_probs(&s1).expect("p1");
            });
            total += time_it(budget / 2.0, || {
                inf.outcome_probs(&s2, &z2).expect("p2");
            });
            total += time_it(budget / 2.0, || {
                inf.decode(&sd, &zd, Some(&zd)).expect("dec");
            });
        }
        println!("full-work depth-3 pre-construction (official shapes, fp32, no reuse): {:.1} ms of model time", total * 1e3);
    }
}
