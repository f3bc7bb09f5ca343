//! The fp32 matrix product's two kernels side by side (`lmap_models::sgemm`): for each shape of
//! lmap's linear layers, MKL's time over gemm's kernel and over lmap's `sgemm_` as the process
//! runs it (gemm with its shape rule where the CPU gets gemm, else MKL). Column-major BLAS terms:
//! C [n × cols] = op(A) [n × k] · op(B) [k × cols]; a linear layer's forward pass is `TN` with
//! cols = the batch's rows, its two gradients `NN` and `NT`.
//! `cargo bench -p lmap-models --bench sgemm [-- --quick]`.

use std::time::Instant;

use lmap_models::sgemm::{self, Kernel};

/// Median seconds per call over 7 samples of `window` seconds each.
fn per_call(window: f64, f: &mut dyn FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut samples: Vec<f64> = (0..7)
        .map(|_| {
            let start = Instant::now();
            let mut calls = 0u32;
            while start.elapsed().as_secs_f64() < window {
                f();
                calls += 1;
            }
            start.elapsed().as_secs_f64() / f64::from(calls)
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[3]
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let window = if quick { 0.004 } else { 0.02 };
    lmap_models::set_threads(1);
    let process_kernel = sgemm::init().unwrap_or_else(|e| panic!("{e}"));
    println!("{}", sgemm::describe());
    println!("MKL's time / gemm's kernel's (lmap's sgemm_ as this process runs it) per cols:");
    let cols_list: &[i32] = &[2, 8, 16, 32, 64, 128, 256, 1024];
    for (ta, tb) in [(b'T', b'N'), (b'N', b'N'), (b'N', b'T')] {
        for &(n, k) in &[
            (128i32, 128i32),
            (384, 128),
            (512, 128),
            (128, 512),
            (37, 128),
        ] {
            let mut line = format!("{}{} n {n:>4} k {k:>4} |", ta as char, tb as char);
            for &cols in cols_list {
                let a = vec![0.5f32; (n * k) as usize];
                let b = vec![0.25f32; (k * cols) as usize];
                let mut c = vec![0f32; (n * cols) as usize];
                let lda = if ta == b'N' { n } else { k };
                let ldb = if tb == b'N' { k } else { cols };
                let mut on = |kernel: Kernel| {
                    per_call(window, &mut || {
                        // SAFETY: a, b and c are sized for these dimensions and leading dimensions.
                        unsafe {
                            sgemm::sgemm_on(
                                kernel,
                                ta,
                                tb,
                                n,
                                cols,
                                k,
                                1.0,
                                a.as_ptr(),
                                lda,
                                b.as_ptr(),
                                ldb,
                                0.0,
                                c.as_mut_ptr(),
                                n,
                            )
                        }
                    })
                };
                let (mkl, gemm) = (on(Kernel::Mkl), on(Kernel::Gemm));
                let (tac, tbc) = (ta as std::ffi::c_char, tb as std::ffi::c_char);
                let lmap = per_call(window, &mut || {
                    // SAFETY: as above, through the exported entry point.
                    unsafe {
                        sgemm::sgemm_(
                            &tac,
                            &tbc,
                            &n,
                            &cols,
                            &k,
                            &1.0,
                            a.as_ptr(),
                            &lda,
                            b.as_ptr(),
                            &ldb,
                            &0.0,
                            c.as_mut_ptr(),
                            &n,
                        )
                    }
                });
                line += &format!(" {cols}: {:.2} ({:.2})", mkl / gemm, mkl / lmap);
            }
            println!("{line}");
        }
    }
    println!("(this process uses {})", process_kernel.name());
}
