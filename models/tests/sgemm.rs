//! libtorch's products reach lmap's `sgemm_` (the test binary exports it, as every lmap binary
//! does: models/build.rs), and each kernel gives libtorch's answer.

use lmap_models::sgemm::{self, Kernel};
use tch::{Device, Kind, Tensor};

#[test]
fn libtorchs_products_come_through_lmaps_sgemm() {
    assert!(
        sgemm::interposed(),
        "the test binary does not export sgemm_ (models/build.rs)"
    );
    let before = sgemm::calls();
    let a = Tensor::ones([64, 32], (Kind::Float, Device::Cpu));
    let b = Tensor::ones([32, 16], (Kind::Float, Device::Cpu));
    let c = a.matmul(&b);
    assert!(
        sgemm::calls() > before,
        "libtorch's matmul did not call lmap's sgemm_"
    );
    assert_eq!(c.double_value(&[3, 5]), 32.0);
}

#[test]
fn both_kernels_agree_with_mkl_on_a_linear_layers_three_products() {
    // y = x·Wᵀ (column-major TN), and the two gradients (NN, NT), at a training batch's rows.
    let (rows, din, dout) = (256i32, 128i32, 96i32);
    let x: Vec<f32> = (0..rows * din)
        .map(|i| ((i * 7919) % 23) as f32 / 11.0 - 1.0)
        .collect();
    let w: Vec<f32> = (0..dout * din)
        .map(|i| ((i * 104729) % 19) as f32 / 9.0 - 1.0)
        .collect();
    let g: Vec<f32> = (0..rows * dout)
        .map(|i| ((i * 31) % 17) as f32 / 8.0 - 1.0)
        .collect();
    let run = |kernel: Kernel| {
        let mut y = vec![f32::NAN; (rows * dout) as usize];
        let mut dx = vec![f32::NAN; (rows * din) as usize];
        let mut dw = vec![f32::NAN; (dout * din) as usize];
        // SAFETY: every buffer holds exactly its matrix, with minimal leading dimensions.
        unsafe {
            // yᵀ [dout × rows] = W [dout × din] (stored as Wᵀ) · xᵀ
            sgemm::sgemm_on(
                kernel,
                b'T',
                b'N',
                dout,
                rows,
                din,
                1.0,
                w.as_ptr(),
                din,
                x.as_ptr(),
                din,
                0.0,
                y.as_mut_ptr(),
                dout,
            );
            // dxᵀ [din × rows] = Wᵀ [din × dout] · gᵀ
            sgemm::sgemm_on(
                kernel,
                b'N',
                b'N',
                din,
                rows,
                dout,
                1.0,
                w.as_ptr(),
                din,
                g.as_ptr(),
                dout,
                0.0,
                dx.as_mut_ptr(),
                din,
            );
            // dWᵀ [din × dout] = xᵀ [din × rows] · g
            sgemm::sgemm_on(
                kernel,
                b'N',
                b'T',
                din,
                dout,
                rows,
                1.0,
                x.as_ptr(),
                din,
                g.as_ptr(),
                dout,
                0.0,
                dw.as_mut_ptr(),
                din,
            );
        }
        [y, dx, dw]
    };
    let (mkl, gemm) = (run(Kernel::Mkl), run(Kernel::Gemm));
    for (which, (m, g)) in ["y", "dx", "dW"].iter().zip(mkl.iter().zip(&gemm)) {
        for (i, (a, b)) in m.iter().zip(g).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + a.abs()),
                "{which}[{i}]: mkl {a}, gemm {b}"
            );
        }
    }
}
