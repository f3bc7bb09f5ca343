//! Which precision a checkpoint is served at: the setting (`auto`, `f32` or `bf16`), the CPU's
//! native bf16 support, and the short warm-up measurement that `auto` decides by.
//!
//! `auto` (the server's default) runs bf16 only where both hold: the CPU multiplies bf16 natively
//! (AMX-BF16 or AVX512-BF16) and one round of the model's own forward passes at representative
//! batches is at least [`BF16_MIN_SPEEDUP`] times faster in bf16 than in f32 on the calling thread.
//! Otherwise f32, the reference. The margin keeps a gain within the measurement's noise from
//! deciding: on an AVX512-BF16 AMD EPYC bf16 measures 0.9–1.1× f32, so two replicas of one model
//! started side by side under load had taken different precisions, and their episodes differed.
//! Without native bf16 the products are emulated: on an AVX2-only AMD EPYC the engine's bf16
//! decisions measured no faster than f32 and libtorch's bf16 matmul ran at 1 GFLOP/s against 80
//! for f32 (`lmap-bench speedup`), so bf16 there only costs accuracy. An explicit `f32` or `bf16`
//! is obeyed; `bf16` without native support comes with a warning.
//!
//! The manifest's `precision` is what the model was validated at, not what the CPU must run: it
//! plays no part here.
//!
//! [`choose`] is the decision (pure given its measurement); [`resolve`] applies it to a model;
//! [`measure`] is the measurement.

use std::time::Instant;

use crate::checkpoint::Checkpoint;
use crate::inference::{InferenceModel, InferenceOptions, Precision};
use crate::ModelError;

/// The configured precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PrecisionSetting {
    /// bf16 where the CPU has native bf16 and it measures at least `BF16_MIN_SPEEDUP` times faster on the model; f32 elsewhere.
    #[default]
    Auto,
    /// Exactly this precision.
    Fixed(Precision),
}

impl PrecisionSetting {
    /// The accepted spellings, for error messages.
    pub const EXPECTED: &'static str = "auto, f32 or bf16";

    pub fn parse(s: &str) -> Result<Self, ModelError> {
        match s {
            "auto" => Ok(PrecisionSetting::Auto),
            "f32" => Ok(PrecisionSetting::Fixed(Precision::F32)),
            "bf16" => Ok(PrecisionSetting::Fixed(Precision::Bf16)),
            other => Err(ModelError::Config(format!(
                "precision: {other:?}, expected {}",
                Self::EXPECTED
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            PrecisionSetting::Auto => "auto",
            PrecisionSetting::Fixed(p) => p.name(),
        }
    }
}

/// The CPU's native bf16 matrix instructions (CPUID).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CpuBf16 {
    /// AMX-BF16: CPUID leaf 7 subleaf 0, EDX bit 22.
    pub amx_bf16: bool,
    /// AVX512-BF16: CPUID leaf 7 subleaf 1, EAX bit 5.
    pub avx512_bf16: bool,
}

impl CpuBf16 {
    /// The CPU this runs on; a CPU that is not x86-64 has neither.
    pub fn detect() -> CpuBf16 {
        #[cfg(target_arch = "x86_64")]
        // The CPUID intrinsics are safe functions from Rust 1.94, unsafe before (MSRV 1.87).
        #[allow(unused_unsafe)]
        {
            use core::arch::x86_64::{__cpuid_count, __get_cpuid_max};
            // SAFETY: the CPUID instruction exists on every x86-64 CPU; leaves above the maximum
            // are not read.
            let (max_leaf, _) = unsafe { __get_cpuid_max(0) };
            if max_leaf < 7 {
                return CpuBf16::default();
            }
            // SAFETY: as above; leaf 7 is within the maximum.
            let leaf7 = unsafe { __cpuid_count(7, 0) };
            // Leaf 7's EAX is its highest subleaf.
            let avx512_bf16 = leaf7.eax >= 1 && {
                // SAFETY: as above; subleaf 1 is within leaf 7's maximum.
                let sub1 = unsafe { __cpuid_count(7, 1) };
                sub1.eax & (1 << 5) != 0
            };
            CpuBf16 {
                amx_bf16: leaf7.edx & (1 << 22) != 0,
                avx512_bf16,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        CpuBf16::default()
    }

    /// bf16 matrix products run on bf16 instructions.
    pub fn native(self) -> bool {
        self.amx_bf16 || self.avx512_bf16
    }

    /// "AMX-BF16 and AVX512-BF16", "AVX512-BF16", … or "no AMX-BF16/AVX512-BF16".
    pub fn describe(self) -> String {
        match (self.amx_bf16, self.avx512_bf16) {
            (true, true) => "AMX-BF16 and AVX512-BF16".into(),
            (true, false) => "AMX-BF16".into(),
            (false, true) => "AVX512-BF16".into(),
            (false, false) => "no AMX-BF16/AVX512-BF16".into(),
        }
    }
}

/// One round of representative forward passes at each precision, milliseconds (the median over
/// the measured rounds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timings {
    pub f32_ms: f64,
    pub bf16_ms: f64,
}

/// The precision chosen, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    pub precision: Precision,
    /// One line for logs and `GetModelInfo`.
    pub reason: String,
    /// What was measured (only `auto` on a CPU with native bf16 measures).
    pub timings: Option<Timings>,
    /// Set when the choice will be slow: bf16 asked for on a CPU without native bf16.
    pub warning: Option<String>,
}

/// bf16's speedup over f32 that `auto` needs before it gives up f32's accuracy (AMX measures about
/// 5×; a gain near 1× is noise and would make replicas of one model disagree).
pub const BF16_MIN_SPEEDUP: f64 = 1.25;

/// The decision. `measure` is called only for `auto` on a CPU with native bf16; bf16 wins only
/// when at least [`BF16_MIN_SPEEDUP`] times faster (anything less keeps the reference).
pub fn choose<E>(
    setting: PrecisionSetting,
    cpu: CpuBf16,
    measure: impl FnOnce() -> Result<Timings, E>,
) -> Result<Resolved, E> {
    let fixed = |precision: Precision, warning: Option<String>| Resolved {
        precision,
        reason: format!("configured: precision = {}", precision.name()),
        timings: None,
        warning,
    };
    Ok(match setting {
        PrecisionSetting::Fixed(Precision::F32) => fixed(Precision::F32, None),
        PrecisionSetting::Fixed(Precision::Bf16) => fixed(
            Precision::Bf16,
            (!cpu.native()).then(|| {
                format!(
                    "bf16 on a CPU with {}: its matrix products are emulated, no faster than f32 \
                     and possibly much slower, at bf16's lower accuracy (precision = auto or f32 \
                     runs f32)",
                    cpu.describe()
                )
            }),
        ),
        PrecisionSetting::Auto if !cpu.native() => Resolved {
            precision: Precision::F32,
            reason: "auto: CPU has no AMX-BF16/AVX512-BF16".into(),
            timings: None,
            warning: None,
        },
        PrecisionSetting::Auto => {
            let t = measure()?;
            let times = format!(
                "on this model's shapes ({:.2} ms vs {:.2} ms)",
                t.bf16_ms, t.f32_ms
            );
            let ratio = t.f32_ms / t.bf16_ms;
            let (precision, reason) = if ratio >= BF16_MIN_SPEEDUP {
                (
                    Precision::Bf16,
                    format!(
                        "auto: CPU has {}; bf16 {ratio:.1}× faster than f32 {times}",
                        cpu.describe()
                    ),
                )
            } else if t.bf16_ms < t.f32_ms {
                (
                    Precision::F32,
                    format!(
                        "auto: CPU has {}, but bf16 is only {ratio:.2}× faster than f32 {times}, \
                         under the {BF16_MIN_SPEEDUP}× that pays for its lower accuracy",
                        cpu.describe()
                    ),
                )
            } else {
                (
                    Precision::F32,
                    format!(
                        "auto: CPU has {}, but bf16 is not faster than f32 {times}",
                        cpu.describe()
                    ),
                )
            };
            Resolved {
                precision,
                reason,
                timings: Some(t),
                warning: None,
            }
        }
    })
}

/// Builds the model for `checkpoint` (with `options`, at the precision [`choose`] picks), measuring
/// on the calling thread when the decision needs it: call it on a thread with the libtorch settings
/// the model will be served with.
pub fn resolve(
    setting: PrecisionSetting,
    cpu: CpuBf16,
    checkpoint: Checkpoint,
    options: InferenceOptions,
) -> Result<(InferenceModel, Resolved), ModelError> {
    let first = match setting {
        PrecisionSetting::Fixed(p) => p,
        PrecisionSetting::Auto => Precision::F32,
    };
    let mut model = InferenceModel::with_options(
        checkpoint,
        InferenceOptions {
            precision: first,
            ..options
        },
    );
    let resolved = choose(setting, cpu, || measure(&mut model))?;
    model.set_precision(resolved.precision);
    Ok((model, resolved))
}

/// Rows of the measured passes: decodes of (s, z, z') rows as tree expansion asks for them
/// (`PREFIXES` distinct (s, z), `OUTCOMES` outcomes each), and the prior's two positions at
/// `PREFIXES` states.
const PREFIXES: usize = 16;
const OUTCOMES: usize = 4;
/// Untimed rounds per precision (the matrix library prepares its kernels per shape).
const WARMUP_ROUNDS: usize = 2;
/// Timed rounds per precision: at least the first, at most the second, within `BUDGET_S`.
const ROUNDS: (usize, usize) = (5, 25);
const BUDGET_S: f64 = 0.25;

/// The median time of one round — the prior at 16 rows (`code_probs`, `outcome_probs`) and a
/// decode of 64 (s, z, z') rows — at f32 and at bf16, on the calling thread. The model is left at
/// the precision it had.
pub fn measure(model: &mut InferenceModel) -> Result<Timings, ModelError> {
    let o = model.obs_dim();
    let k = model.codebook_size() as u32;
    // Distinct rows (duplicate merging would otherwise shrink the batch), deterministic values in
    // the range of normalized states.
    let mut x = 0x9e37_79b9_u32;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        x
    };
    let states: Vec<f32> = (0..PREFIXES * o)
        .map(|_| (next() as f32 / u32::MAX as f32) * 2.0 - 1.0)
        .collect();
    let codes: Vec<u32> = (0..PREFIXES).map(|_| next() % k).collect();
    let rows = PREFIXES * OUTCOMES;
    let decode_states: Vec<f32> = (0..rows)
        .flat_map(|r| {
            states[(r / OUTCOMES) * o..(r / OUTCOMES + 1) * o]
                .iter()
                .copied()
        })
        .collect();
    let decode_codes: Vec<u32> = (0..rows).map(|r| codes[r / OUTCOMES]).collect();
    let outcomes: Vec<u32> = (0..rows).map(|_| next() % k).collect();
    let round = |m: &InferenceModel| -> Result<f64, ModelError> {
        let t = Instant::now();
        m.code_probs(&states)?;
        m.outcome_probs(&states, &codes)?;
        m.decode(&decode_states, &decode_codes, Some(&outcomes))?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    let before = model.options().precision;
    let counters = model.counters();
    let median = |p: Precision, m: &mut InferenceModel| -> Result<f64, ModelError> {
        m.set_precision(p);
        for _ in 0..WARMUP_ROUNDS {
            round(m)?;
        }
        let started = Instant::now();
        let mut ms = Vec::with_capacity(ROUNDS.1);
        while ms.len() < ROUNDS.0
            || (ms.len() < ROUNDS.1 && started.elapsed().as_secs_f64() < BUDGET_S)
        {
            ms.push(round(m)?);
        }
        ms.sort_by(f64::total_cmp);
        Ok(ms[ms.len() / 2])
    };
    let f32_ms = median(Precision::F32, model)?;
    let bf16_ms = median(Precision::Bf16, model)?;
    model.set_precision(before);
    model.set_counters(counters);
    Ok(Timings { f32_ms, bf16_ms })
}

#[cfg(test)]
mod tests {
    use super::*;

    const NONE: CpuBf16 = CpuBf16 {
        amx_bf16: false,
        avx512_bf16: false,
    };
    const AMX: CpuBf16 = CpuBf16 {
        amx_bf16: true,
        avx512_bf16: false,
    };
    const AVX512: CpuBf16 = CpuBf16 {
        amx_bf16: false,
        avx512_bf16: true,
    };

    fn times(f32_ms: f64, bf16_ms: f64) -> impl FnOnce() -> Result<Timings, String> {
        move || Ok(Timings { f32_ms, bf16_ms })
    }

    fn unmeasured() -> Result<Timings, String> {
        Err("measured although the decision does not need it".into())
    }

    #[test]
    fn settings_parse_and_name_and_refuse_other_spellings() {
        for s in ["auto", "f32", "bf16"] {
            assert_eq!(PrecisionSetting::parse(s).unwrap().name(), s);
        }
        assert_eq!(PrecisionSetting::default(), PrecisionSetting::Auto);
        for bad in ["", "AUTO", "fp32", "fp16", "bf16 "] {
            let e = PrecisionSetting::parse(bad).unwrap_err().to_string();
            assert!(
                e.contains("precision") && e.contains("auto, f32 or bf16"),
                "{e}"
            );
        }
    }

    #[test]
    fn auto_without_native_bf16_is_f32_and_measures_nothing() {
        let r = choose(PrecisionSetting::Auto, NONE, unmeasured).unwrap();
        assert_eq!(r.precision, Precision::F32);
        assert_eq!(r.reason, "auto: CPU has no AMX-BF16/AVX512-BF16");
        assert_eq!((r.timings, r.warning), (None, None));
    }

    #[test]
    fn auto_with_native_bf16_takes_the_faster_precision() {
        for cpu in [AMX, AVX512] {
            let r = choose(PrecisionSetting::Auto, cpu, times(1.8, 1.0)).unwrap();
            assert_eq!(r.precision, Precision::Bf16);
            assert!(r.reason.starts_with("auto: CPU has "), "{}", r.reason);
            assert!(
                r.reason.ends_with(
                    "bf16 1.8× faster than f32 on this model's shapes (1.00 ms vs 1.80 ms)"
                ),
                "{}",
                r.reason
            );
            assert_eq!(
                r.timings,
                Some(Timings {
                    f32_ms: 1.8,
                    bf16_ms: 1.0
                })
            );
            assert_eq!(r.warning, None);

            let r = choose(PrecisionSetting::Auto, cpu, times(1.0, 1.3)).unwrap();
            assert_eq!(r.precision, Precision::F32);
            assert!(
                r.reason.contains("bf16 is not faster than f32"),
                "{}",
                r.reason
            );
            // A tie keeps the reference, and so does a gain under the margin.
            let r = choose(PrecisionSetting::Auto, cpu, times(1.0, 1.0)).unwrap();
            assert_eq!(r.precision, Precision::F32);
            let r = choose(PrecisionSetting::Auto, cpu, times(1.1, 1.0)).unwrap();
            assert_eq!(r.precision, Precision::F32);
            assert!(
                r.reason.contains("bf16 is only 1.10× faster than f32")
                    && r.reason.contains("under the 1.25×"),
                "{}",
                r.reason
            );
            let r = choose(PrecisionSetting::Auto, cpu, times(1.25, 1.0)).unwrap();
            assert_eq!(r.precision, Precision::Bf16);
        }
        let r = choose(PrecisionSetting::Auto, AMX, times(2.0, 1.0)).unwrap();
        assert!(
            r.reason.starts_with("auto: CPU has AMX-BF16; "),
            "{}",
            r.reason
        );
    }

    #[test]
    fn a_failed_measurement_is_an_error_not_a_choice() {
        let e = choose(PrecisionSetting::Auto, AMX, unmeasured).unwrap_err();
        assert!(e.contains("measured"));
    }

    #[test]
    fn explicit_precisions_are_obeyed_without_measuring() {
        for cpu in [NONE, AMX, AVX512] {
            let r = choose(PrecisionSetting::Fixed(Precision::F32), cpu, unmeasured).unwrap();
            assert_eq!(r.precision, Precision::F32);
            assert_eq!(r.reason, "configured: precision = f32");
            assert_eq!(r.warning, None);
            let r = choose(PrecisionSetting::Fixed(Precision::Bf16), cpu, unmeasured).unwrap();
            assert_eq!(r.precision, Precision::Bf16);
            assert_eq!(r.reason, "configured: precision = bf16");
            // bf16 without native support: obeyed, with a warning that it will be slow.
            assert_eq!(r.warning.is_some(), cpu == NONE);
        }
        let w = choose(PrecisionSetting::Fixed(Precision::Bf16), NONE, unmeasured)
            .unwrap()
            .warning
            .unwrap();
        assert!(
            w.contains("no AMX-BF16/AVX512-BF16") && w.contains("slower"),
            "{w}"
        );
    }

    #[test]
    fn describe_names_what_the_cpu_has() {
        assert_eq!(NONE.describe(), "no AMX-BF16/AVX512-BF16");
        assert_eq!(AMX.describe(), "AMX-BF16");
        assert_eq!(AVX512.describe(), "AVX512-BF16");
        let both = CpuBf16 {
            amx_bf16: true,
            avx512_bf16: true,
        };
        assert_eq!(both.describe(), "AMX-BF16 and AVX512-BF16");
        assert!(both.native() && AMX.native() && AVX512.native() && !NONE.native());
    }
}
