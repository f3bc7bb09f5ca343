//! Every foreign call and every `unsafe` block of the engine, behind safe functions.
//!
//! The matrix products are BLAS's: f32 through lmap's `sgemm_` (`crate::sgemm`: MKL's or the gemm
//! crate's kernels, whichever the process chose), bf16 MKL's, inside libtorch_cpu (the pinned
//! x86-64 wheel is built with MKL): row-major products with f32 outputs accumulated in place,
//! which libtorch's tensor API cannot give. The wrappers check every slice length against the dimensions and convert the
//! dimensions to BLAS's `i32` with `i32::try_from`; a violation is a bug in the caller (the
//! engine sizes every buffer itself), so it panics with a message that names the argument, as the
//! engine's other internal checks do.

use super::kernels::Bf16;

extern "C" {
    fn cblas_gemm_bf16bf16f32(
        layout: i32,
        transa: i32,
        transb: i32,
        m: i32,
        n: i32,
        k: i32,
        alpha: f32,
        a: *const u16,
        lda: i32,
        b: *const u16,
        ldb: i32,
        beta: f32,
        c: *mut f32,
        ldc: i32,
    );
}

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;

/// A product's dimension as BLAS's `i32`; panics (naming it) where it does not fit.
fn dim(what: &str, v: usize) -> i32 {
    i32::try_from(v)
        .unwrap_or_else(|_| panic!("matrix product: {what} = {v} exceeds BLAS's i32 range"))
}

/// The dimensions of c [m, n] (+)= a [m, k] · wᵀ (w [n, k]) as `i32`, after checking that the
/// slices hold exactly these shapes, so that BLAS reads and writes only inside them.
fn checked((a, w, c): (usize, usize, usize), m: usize, n: usize, k: usize) -> (i32, i32, i32) {
    let (mi, ni, ki) = (dim("m", m), dim("n", n), dim("k", k));
    for (what, len, rows, cols) in [("a", a, m, k), ("w", w, n, k), ("c", c, m, n)] {
        assert!(
            rows.checked_mul(cols) == Some(len),
            "matrix product: {what} holds {len} elements, not {rows}·{cols} \
             (m = {m}, n = {n}, k = {k})"
        );
    }
    (mi, ni, ki)
}

/// c [m, n] (+)= a [m, k] · wᵀ in f32, w [n, k] row-major, or [k, n] row-major where `w_in_out`;
/// `accumulate` adds onto c.
#[allow(clippy::too_many_arguments)]
pub(super) fn sgemm(
    a: &[f32],
    w: &[f32],
    w_in_out: bool,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    let (mi, ni, ki) = checked((a.len(), w.len(), c.len()), m, n, k);
    // Column-major BLAS: cᵀ [n, m] = W [n, k] · aᵀ, W read from w [n, k] row-major as its
    // transpose (`T`, leading dimension k), or from w [k, n] row-major as itself (`N`, n).
    let (rows, cols) = (ni, mi);
    let (trans_w, ld_w) = if w_in_out { (b"N", ni) } else { (b"T", ki) };
    let beta = if accumulate { 1.0f32 } else { 0.0 };
    // SAFETY: `checked` proved a.len() = m·k, w.len() = n·k and c.len() = m·n with every
    // dimension within i32, so with these leading dimensions (k or n for w, k for a, n for c) the
    // routine reads a and w and writes c only inside the slices; c is borrowed mutably, so it aliases neither input.
    // Every scalar argument points at a live local, read during the call only.
    unsafe {
        crate::sgemm::sgemm_(
            trans_w.as_ptr().cast(),
            b"N".as_ptr().cast(),
            &rows,
            &cols,
            &ki,
            &1.0,
            w.as_ptr(),
            &ld_w,
            a.as_ptr(),
            &ki,
            &beta,
            c.as_mut_ptr(),
            &rows,
        );
    }
}

/// c [m, n] (+)= a [m, k] · wᵀ with bf16 inputs and f32 results, w [n, k] row-major;
/// `accumulate` adds onto c.
pub(super) fn gemm_bf16(
    a: &[Bf16],
    w: &[Bf16],
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    let (mi, ni, ki) = checked((a.len(), w.len(), c.len()), m, n, k);
    // SAFETY: `checked` proved a.len() = m·k, w.len() = n·k and c.len() = m·n with every
    // dimension within i32, so with row-major leading dimensions (k, k, n) the routine reads a
    // and w and writes c only inside the slices; c is borrowed mutably, so it aliases neither
    // input. `Bf16` is `repr(transparent)` over `u16`, so the pointer casts keep the layout.
    unsafe {
        cblas_gemm_bf16bf16f32(
            ROW_MAJOR,
            NO_TRANS,
            TRANS,
            mi,
            ni,
            ki,
            1.0,
            a.as_ptr() as *const u16,
            ki,
            w.as_ptr() as *const u16,
            ki,
            if accumulate { 1.0 } else { 0.0 },
            c.as_mut_ptr(),
            ni,
        );
    }
}

/// Elementwise work that should be compiled for the widest vector unit the CPU has. `run` is
/// meant to be `#[inline(always)]`, so that its loops are compiled inside [`widest`]'s
/// AVX-512 copy.
pub(super) trait Wide {
    fn run(self);
}

/// Runs `work` compiled with AVX-512 (16 lanes) where the CPU has it, else as the crate's
/// baseline build (`x86-64-v3`: 8 lanes).
pub(super) fn widest<W: Wide>(work: W) {
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn avx512<W: Wide>(work: W) {
        work.run()
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: a `target_feature` function may only run on a CPU with that feature, and
        // avx512f was detected just above.
        unsafe { avx512(work) };
    } else {
        work.run();
    }
    #[cfg(not(target_arch = "x86_64"))]
    work.run();
}

/// Keeps freed memory in the process's heap instead of returning it to the system: a pass
/// allocates and frees row buffers of hundreds of kilobytes, which glibc would otherwise map
/// and unmap each time, paying a page fault per 4 KiB page (measured: 14× fewer faults and a
/// fifth off a pass). Process-wide and idempotent; the heap keeps its high-water mark.
pub(crate) fn keep_freed_memory() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only changes allocator parameters.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
            libc::mallopt(libc::M_TOP_PAD, 16 << 20);
        }
    });
}
