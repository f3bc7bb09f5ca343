//! The process's single-precision matrix product, BLAS's `sgemm_`: libtorch's (every linear layer
//! of training and of the reference graph) and the inference engine's alike.
//!
//! libtorch_cpu carries MKL and calls its `sgemm_` through the dynamic linker. MKL chooses its
//! kernels by the CPU's vendor: on an AMD EPYC with AVX-512 it runs AVX2 kernels, 65–80 GFLOP/s on
//! one core where the gemm crate's AVX-512 kernels reach 130–194 (family-26 EPYC, 2026-12-25;
//! `cargo bench -p lmap-models --bench sgemm` prints both per shape, `--bench models` a training
//! step and a decoder pass with each). So
//! lmap's binaries define `sgemm_` here and export it (build.rs: `--export-dynamic-symbol`): the
//! dynamic linker binds libtorch's calls to it as well, and each call runs on the [`Kernel`] chosen
//! once per process: gemm where the CPU is not Intel's and has AVX-512F, MKL elsewhere (Intel's
//! own kernels; on AVX2-only CPUs gemm has not been measured ahead). `LMAP_SGEMM=mkl|gemm|auto`
//! overrides the choice. Under gemm, the shapes where gemm's kernels lose (a transposed A with few
//! columns of C, see `gemm_is_faster`) still go to MKL, and so does a call made while MKL may use
//! more than one thread (gemm runs on the calling thread only).
//!
//! The same library built as a cdylib (`target/release/liblmap_sgemm.so`) is preloaded into the Python
//! processes that train with torch (SAC behaviour policies, the d3rlpy baselines:
//! `scripts/sgemm_preload.sh`), whose torch loads MKL the same way: both sides of an equal-compute
//! comparison then run the same products. There MKL is found through libtorch_cpu's handle, and a
//! process without torch never calls in. One kernel per process keeps its runs reproducible: the two
//! kernels' sums differ in their last bits.

use std::ffi::{c_char, c_void};
use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};

/// Which routine computes the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// MKL's `sgemm_`, inside libtorch_cpu.
    Mkl,
    /// The gemm crate's kernels (AVX-512 where the CPU has it), on the calling thread.
    Gemm,
}

impl Kernel {
    /// The accepted spellings of `LMAP_SGEMM`, for error messages.
    pub const EXPECTED: &'static str = "auto, mkl or gemm";

    /// `LMAP_SGEMM`'s value: `Some(kernel)`, or `None` for `auto`.
    pub fn parse(s: &str) -> Result<Option<Kernel>, String> {
        match s {
            "auto" => Ok(None),
            "mkl" => Ok(Some(Kernel::Mkl)),
            "gemm" => Ok(Some(Kernel::Gemm)),
            other => Err(format!(
                "LMAP_SGEMM: {other:?}, expected {}",
                Self::EXPECTED
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Mkl => "mkl",
            Kernel::Gemm => "gemm",
        }
    }

    /// `auto`'s choice on a CPU of this vendor with or without AVX-512F.
    pub fn for_cpu(intel: bool, avx512f: bool) -> Kernel {
        if !intel && avx512f {
            Kernel::Gemm
        } else {
            Kernel::Mkl
        }
    }
}

/// The CPU's vendor is Intel (CPUID leaf 0: "GenuineIntel").
fn cpu_is_intel() -> bool {
    #[cfg(target_arch = "x86_64")]
    // The CPUID intrinsics are safe functions from Rust 1.94, unsafe before (MSRV 1.87).
    #[allow(unused_unsafe)]
    {
        // SAFETY: leaf 0 exists on every x86-64 CPU.
        let r = unsafe { core::arch::x86_64::__cpuid(0) };
        let mut vendor = [0u8; 12];
        vendor[..4].copy_from_slice(&r.ebx.to_le_bytes());
        vendor[4..8].copy_from_slice(&r.edx.to_le_bytes());
        vendor[8..].copy_from_slice(&r.ecx.to_le_bytes());
        &vendor == b"GenuineIntel"
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

fn cpu_has_avx512f() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

const UNSET: u8 = 0;
const MKL: u8 = 1;
const GEMM: u8 = 2;
static KERNEL: AtomicU8 = AtomicU8::new(UNSET);
/// Calls of [`sgemm_`] since the process started (libtorch's and the engine's).
static CALLS: AtomicU64 = AtomicU64::new(0);

/// Chooses the kernel from `LMAP_SGEMM` and the CPU; an invalid value is an error that names the
/// variable. The binaries call it first thing so that a bad value stops them; the first product
/// calls it otherwise (and takes `auto` over an invalid value, with a warning).
pub fn init() -> Result<Kernel, String> {
    let configured = match std::env::var("LMAP_SGEMM") {
        Ok(v) => Kernel::parse(&v)?,
        Err(_) => None,
    };
    let kernel = configured.unwrap_or_else(|| Kernel::for_cpu(cpu_is_intel(), cpu_has_avx512f()));
    set_kernel(kernel);
    Ok(kernel)
}

/// The kernel in use (choosing it if nothing has).
pub fn kernel() -> Kernel {
    match KERNEL.load(Ordering::Relaxed) {
        MKL => Kernel::Mkl,
        GEMM => Kernel::Gemm,
        _ => init().unwrap_or_else(|e| {
            eprintln!("warning: {e}; using auto");
            let k = Kernel::for_cpu(cpu_is_intel(), cpu_has_avx512f());
            set_kernel(k);
            k
        }),
    }
}

/// Switches the kernel for every later call in the process (the benchmark's side-by-side runs).
pub fn set_kernel(kernel: Kernel) {
    let v = match kernel {
        Kernel::Mkl => MKL,
        Kernel::Gemm => GEMM,
    };
    KERNEL.store(v, Ordering::Relaxed);
}

/// Products computed through [`sgemm_`] so far.
pub fn calls() -> u64 {
    CALLS.load(Ordering::Relaxed)
}

/// [`calls`] for a process that preloads this library (tests/test_sgemm_preload.py reads it).
#[no_mangle]
pub extern "C" fn lmap_sgemm_calls() -> u64 {
    calls()
}

/// Whether libtorch's products reach [`sgemm_`]: the process's global `sgemm_` is this one, which
/// needs the binary to export it (build.rs). Where it is not, libtorch stays on MKL.
pub fn interposed() -> bool {
    // SAFETY: dlsym with a NUL-terminated name only looks the symbol up.
    let global = unsafe { libc::dlsym(libc::RTLD_DEFAULT, c"sgemm_".as_ptr()) };
    std::ptr::eq(global, sgemm_ as *const c_void)
}

/// One line for a binary's log: the kernel and why.
pub fn describe() -> String {
    let k = kernel();
    let why = match (std::env::var("LMAP_SGEMM").ok(), k) {
        (Some(v), _) if v != "auto" => "set by LMAP_SGEMM".to_string(),
        (_, Kernel::Gemm) => {
            "AVX-512 on a CPU that is not Intel's, where MKL runs AVX2 kernels".into()
        }
        (_, Kernel::Mkl) if cpu_is_intel() => "Intel CPU".into(),
        (_, Kernel::Mkl) => "no AVX-512".into(),
    };
    let reach = if interposed() {
        ""
    } else {
        "; libtorch's own products stay on MKL (sgemm_ is not exported)"
    };
    format!("fp32 matrix products: {} ({why}){reach}", k.name())
}

type SgemmFn = unsafe extern "C" fn(
    *const c_char,
    *const c_char,
    *const i32,
    *const i32,
    *const i32,
    *const f32,
    *const f32,
    *const i32,
    *const f32,
    *const i32,
    *const f32,
    *mut f32,
    *const i32,
);

/// The address of MKL's `name` in this process: the next definition after lmap's own (libtorch_cpu,
/// where a binary links it), else libtorch_cpu's where torch loaded it out of the global scope
/// (Python loads extension modules `RTLD_LOCAL`, beyond `RTLD_NEXT`'s reach); `None` without it.
fn mkl_symbol(name: &std::ffi::CStr) -> Option<usize> {
    let own = sgemm_ as *const c_void;
    // SAFETY: dlsym and dlopen with NUL-terminated names only look up; RTLD_NOLOAD loads nothing.
    unsafe {
        let next = libc::dlsym(libc::RTLD_NEXT, name.as_ptr());
        if !next.is_null() && !std::ptr::eq(next, own) {
            return Some(next as usize);
        }
        let torch = libc::dlopen(
            c"libtorch_cpu.so".as_ptr(),
            libc::RTLD_NOLOAD | libc::RTLD_LAZY,
        );
        if torch.is_null() {
            return None;
        }
        let p = libc::dlsym(torch, name.as_ptr());
        (!p.is_null() && !std::ptr::eq(p, own)).then_some(p as usize)
    }
}

/// MKL's `sgemm_`, looked up at the first product (torch is loaded by then).
fn mkl_sgemm() -> Option<SgemmFn> {
    static MKL: std::sync::OnceLock<Option<usize>> = std::sync::OnceLock::new();
    let addr = (*MKL.get_or_init(|| mkl_symbol(c"sgemm_")))?;
    // SAFETY: the address is the `sgemm_` of libtorch_cpu's MKL, whose signature is BLAS's.
    Some(unsafe { std::mem::transmute::<usize, SgemmFn>(addr) })
}

/// The threads MKL may use on this thread (1 where MKL is absent).
fn mkl_max_threads() -> i32 {
    static F: std::sync::OnceLock<Option<usize>> = std::sync::OnceLock::new();
    match *F.get_or_init(|| mkl_symbol(c"mkl_get_max_threads")) {
        // SAFETY: MKL's service function takes no arguments and only reads its settings.
        Some(addr) => unsafe { std::mem::transmute::<usize, extern "C" fn() -> i32>(addr)() },
        None => 1,
    }
}

/// Whether gemm is the faster of the two for a call of this shape (on the CPUs it is chosen for).
/// With A transposed (a linear layer's forward pass; `cols` = the batch's rows) gemm packs A for
/// every call, which pays only over enough columns: below 64, or below k/4 (the 512-deep
/// projection back from the feed-forward layer), it ran 0.2–1.0× MKL's speed. Every other shape
/// ran 1.2–3× (`cargo bench -p lmap-models --bench sgemm`, family-26 AMD EPYC, 2026-12-25).
fn gemm_is_faster(transa: u8, cols: i32, k: i32) -> bool {
    !matches!(transa, b'T' | b't' | b'C' | b'c') || cols >= 64.max(k / 4)
}

/// A matrix operand as the gemm crate takes it: base pointer, column stride, row stride.
type Operand = (*const f32, isize, isize);

/// op(X) of a column-major `x` with leading dimension `ld`, `rows × cols` once op is applied;
/// `None` for a transpose flag BLAS does not know or a leading dimension too small.
fn operand(x: *const f32, trans: u8, rows: usize, cols: usize, ld: usize) -> Option<Operand> {
    match trans {
        b'N' | b'n' if ld >= rows.max(1) => Some((x, ld as isize, 1)),
        b'T' | b't' | b'C' | b'c' if ld >= cols.max(1) => Some((x, 1, ld as isize)),
        _ => None,
    }
}

/// C = alpha·op(A)·op(B) + beta·C (column-major, BLAS's semantics: C is not read when beta is 0,
/// A and B are not read when alpha is 0 or k is 0) on the gemm crate's kernels. `false` where an
/// argument is invalid, which MKL then reports as BLAS does.
///
/// # Safety
/// The pointers must hold the matrices their dimensions and leading dimensions describe.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_sgemm(
    transa: u8,
    transb: u8,
    m: i32,
    n: i32,
    k: i32,
    alpha: f32,
    a: *const f32,
    lda: i32,
    b: *const f32,
    ldb: i32,
    beta: f32,
    c: *mut f32,
    ldc: i32,
) -> bool {
    let dims = |v: i32| usize::try_from(v).ok();
    let (Some(m), Some(n), Some(k), Some(lda), Some(ldb), Some(ldc)) =
        (dims(m), dims(n), dims(k), dims(lda), dims(ldb), dims(ldc))
    else {
        return false;
    };
    let (Some(lhs), Some(rhs)) = (operand(a, transa, m, k, lda), operand(b, transb, k, n, ldb))
    else {
        return false;
    };
    if ldc < m.max(1) {
        return false;
    }
    if m == 0 || n == 0 {
        return true;
    }
    if alpha == 0.0 || k == 0 {
        for j in 0..n {
            // SAFETY: column j of C holds m elements from c + j·ldc (the caller's contract).
            let col = unsafe { std::slice::from_raw_parts_mut(c.add(j * ldc), m) };
            if beta == 0.0 {
                col.fill(0.0);
            } else {
                col.iter_mut().for_each(|x| *x *= beta);
            }
        }
        return true;
    }
    // gemm computes dst := α·dst + β·lhs·rhs, reading dst only when asked.
    // SAFETY: the operands' strides were derived from the dimensions and leading dimensions just
    // checked, which the caller's contract makes valid for the pointers.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            ldc as isize,
            1,
            beta != 0.0,
            lhs.0,
            lhs.1,
            lhs.2,
            rhs.0,
            rhs.1,
            rhs.2,
            beta,
            alpha,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    };
    true
}

/// One product on exactly `kernel`: C = alpha·op(A)·op(B) + beta·C, column-major, BLAS's
/// semantics (gemm hands an argument it rejects to MKL, which reports it as BLAS does).
///
/// # Safety
/// The pointers must hold the matrices their dimensions and leading dimensions describe.
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm_on(
    kernel: Kernel,
    transa: u8,
    transb: u8,
    m: i32,
    n: i32,
    k: i32,
    alpha: f32,
    a: *const f32,
    lda: i32,
    b: *const f32,
    ldb: i32,
    beta: f32,
    c: *mut f32,
    ldc: i32,
) {
    // SAFETY: the caller's contract, passed on.
    if kernel == Kernel::Gemm
        && unsafe { gemm_sgemm(transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc) }
    {
        return;
    }
    let (ta, tb) = (transa as c_char, transb as c_char);
    match mkl_sgemm() {
        // SAFETY: the same arguments, by pointer to live locals, to MKL's routine of BLAS's contract.
        Some(mkl) => unsafe {
            mkl(
                &ta, &tb, &m, &n, &k, &alpha, a, &lda, b, &ldb, &beta, c, &ldc,
            )
        },
        // What BLAS's xerbla says, without its exit: a preloaded library must not end its host.
        None if kernel == Kernel::Gemm => eprintln!(
            "sgemm_: invalid argument (transa {:?}, transb {:?}, m {m}, n {n}, k {k}, lda {lda}, \
             ldb {ldb}, ldc {ldc}); C left unchanged",
            transa as char, transb as char
        ),
        None => panic!("sgemm_on(Mkl): MKL is not loaded in this process"),
    }
}

/// BLAS's single-precision matrix product (Fortran interface: every argument by pointer,
/// column-major). Exported by lmap's binaries, so libtorch's calls come here too.
///
/// # Safety
/// BLAS's contract: valid pointers to the scalars, and matrices that hold what their dimensions
/// and leading dimensions describe.
#[no_mangle]
pub unsafe extern "C" fn sgemm_(
    transa: *const c_char,
    transb: *const c_char,
    m: *const i32,
    n: *const i32,
    k: *const i32,
    alpha: *const f32,
    a: *const f32,
    lda: *const i32,
    b: *const f32,
    ldb: *const i32,
    beta: *const f32,
    c: *mut f32,
    ldc: *const i32,
) {
    CALLS.fetch_add(1, Ordering::Relaxed);
    // SAFETY: BLAS's contract makes every scalar pointer valid to read.
    let (ta, tb, m, n, k, alpha, lda, ldb, beta, ldc) = unsafe {
        (
            *transa as u8,
            *transb as u8,
            *m,
            *n,
            *k,
            *alpha,
            *lda,
            *ldb,
            *beta,
            *ldc,
        )
    };
    let gemm = match kernel() {
        _ if mkl_sgemm().is_none() => true,
        Kernel::Gemm => gemm_is_faster(ta, n, k) && mkl_max_threads() <= 1,
        Kernel::Mkl => false,
    };
    let kernel = if gemm { Kernel::Gemm } else { Kernel::Mkl };
    // SAFETY: the caller's contract, passed on.
    unsafe { sgemm_on(kernel, ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// C = alpha·op(A)·op(B) + beta·C by its definition, in f64 (column-major; C not read when
    /// beta is 0).
    #[allow(clippy::too_many_arguments)]
    fn reference(
        ta: u8,
        tb: u8,
        (m, n, k): (usize, usize, usize),
        alpha: f32,
        a: &[f32],
        lda: usize,
        b: &[f32],
        ldb: usize,
        beta: f32,
        c: &mut [f32],
        ldc: usize,
    ) {
        let at = |i: usize, l: usize| {
            if ta == b'N' {
                a[i + l * lda]
            } else {
                a[l + i * lda]
            }
        };
        let bt = |l: usize, j: usize| {
            if tb == b'N' {
                b[l + j * ldb]
            } else {
                b[j + l * ldb]
            }
        };
        for j in 0..n {
            for i in 0..m {
                let dot: f64 = (0..k)
                    .map(|l| f64::from(at(i, l)) * f64::from(bt(l, j)))
                    .sum();
                let old = if beta == 0.0 {
                    0.0
                } else {
                    f64::from(beta) * f64::from(c[i + j * ldc])
                };
                c[i + j * ldc] = (f64::from(alpha) * dot + old) as f32;
            }
        }
    }

    /// Elements a column-major `rows × cols` (after op) operand with leading dimension `ld` spans.
    fn size(trans: u8, rows: usize, cols: usize, ld: usize) -> usize {
        ld * if trans == b'N' { cols } else { rows }.max(1)
    }

    #[test]
    fn gemm_computes_blas_products_for_every_transpose_scale_and_leading_dimension() {
        let mut seed = 7u64;
        let mut uniform = move || {
            // xorshift64*: test data only.
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        };
        let mut cases = 0;
        for &(m, n, k) in &[
            (1, 1, 1),
            (2, 2, 32),
            (37, 5, 128),
            (64, 96, 17),
            (130, 33, 257),
        ] {
            for ta in [b'N', b'T'] {
                for tb in [b'N', b'T'] {
                    for &(alpha, beta) in &[(1.0f32, 0.0f32), (1.0, 1.0), (-0.5, 2.0), (0.0, 0.5)] {
                        let pad = cases % 3;
                        let lda = if ta == b'N' { m } else { k } + pad;
                        let ldb = if tb == b'N' { k } else { n } + pad;
                        let ldc = m + pad;
                        let a: Vec<f32> = (0..size(ta, m, k, lda)).map(|_| uniform()).collect();
                        let b: Vec<f32> = (0..size(tb, k, n, ldb)).map(|_| uniform()).collect();
                        let mut want: Vec<f32> = (0..ldc * n).map(|_| uniform()).collect();
                        if beta == 0.0 {
                            // BLAS does not read C when beta is 0: NaN must not come through.
                            want.iter_mut().for_each(|x| *x = f32::NAN);
                        }
                        let mut got = want.clone();
                        reference(
                            ta,
                            tb,
                            (m, n, k),
                            alpha,
                            &a,
                            lda,
                            &b,
                            ldb,
                            beta,
                            &mut want,
                            ldc,
                        );
                        // SAFETY: the buffers are sized for these dimensions.
                        let done = unsafe {
                            gemm_sgemm(
                                ta,
                                tb,
                                m as i32,
                                n as i32,
                                k as i32,
                                alpha,
                                a.as_ptr(),
                                lda as i32,
                                b.as_ptr(),
                                ldb as i32,
                                beta,
                                got.as_mut_ptr(),
                                ldc as i32,
                            )
                        };
                        assert!(done, "gemm rejected valid arguments");
                        for j in 0..n {
                            for i in 0..ldc {
                                let (x, y) = (want[i + j * ldc], got[i + j * ldc]);
                                if i >= m {
                                    // Rows past m are not C's: nothing may write them.
                                    assert!(x.to_bits() == y.to_bits(), "padding changed");
                                    continue;
                                }
                                assert!(
                                    (x - y).abs() <= 1e-4 * (1.0 + x.abs()),
                                    "{m}x{n}x{k} {} {} α {alpha} β {beta}: C[{i},{j}] = {y}, want {x}",
                                    ta as char, tb as char
                                );
                            }
                        }
                        cases += 1;
                    }
                }
            }
        }
        assert_eq!(cases, 5 * 4 * 4);
    }

    #[test]
    fn an_invalid_argument_is_left_to_blas() {
        let (a, b) = (vec![1.0f32; 4], vec![1.0f32; 4]);
        let mut c = vec![0.0f32; 4];
        // SAFETY: nothing is read or written for rejected arguments.
        let rejected = |ta: u8, m: i32, lda: i32, c: &mut [f32]| unsafe {
            !gemm_sgemm(
                ta,
                b'N',
                m,
                2,
                2,
                1.0,
                a.as_ptr(),
                lda,
                b.as_ptr(),
                2,
                0.0,
                c.as_mut_ptr(),
                2,
            )
        };
        assert!(rejected(b'X', 2, 2, &mut c), "unknown transpose flag");
        assert!(rejected(b'N', 2, 1, &mut c), "lda below m");
        assert!(rejected(b'N', -1, 2, &mut c), "negative m");
        assert_eq!(c, vec![0.0; 4]);
    }

    #[test]
    fn auto_takes_gemm_only_off_intel_with_avx512() {
        assert_eq!(Kernel::for_cpu(false, true), Kernel::Gemm);
        assert_eq!(Kernel::for_cpu(true, true), Kernel::Mkl);
        assert_eq!(Kernel::for_cpu(false, false), Kernel::Mkl);
        // A transposed A goes to gemm from 64 columns of C, or k/4 where that is more.
        assert!(gemm_is_faster(b'N', 2, 512) && gemm_is_faster(b'N', 1, 1));
        assert!(!gemm_is_faster(b'T', 63, 128) && gemm_is_faster(b'T', 64, 128));
        assert!(!gemm_is_faster(b't', 64, 512) && gemm_is_faster(b'T', 128, 512));
        assert_eq!(Kernel::parse("auto"), Ok(None));
        assert_eq!(Kernel::parse("gemm"), Ok(Some(Kernel::Gemm)));
        let err = Kernel::parse("blis").unwrap_err();
        assert!(
            err.contains("LMAP_SGEMM") && err.contains("\"blis\""),
            "{err}"
        );
    }
}
