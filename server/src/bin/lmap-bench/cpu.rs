//! The CPU a benchmark runs on, and the official planner's latency measured on it.

use lmap_models::precision::CpuBf16;

/// The CPU this runs on: `/proc/cpuinfo`'s model name and AVX-512F flag, and the native bf16
/// instructions as the server's `precision = auto` detects them (CPUID).
#[derive(Debug, Clone, Default)]
pub(crate) struct CpuId {
    pub(crate) model: String,
    pub(crate) bf16: CpuBf16,
    pub(crate) avx512f: bool,
}

impl CpuId {
    pub(crate) fn read() -> CpuId {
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
            bf16: CpuBf16::detect(),
            avx512f: has("avx512f"),
        }
    }

    pub(crate) fn describe(&self) -> String {
        let mut flags = Vec::new();
        for (on, name) in [
            (self.bf16.amx_bf16, "amx_bf16"),
            (self.bf16.avx512_bf16, "avx512_bf16"),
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
pub(crate) struct OfficialReference {
    /// How the docs name the CPU.
    pub(crate) cpu: &'static str,
    /// Whether a CPU is the one it was measured on.
    pub(crate) matches: fn(&CpuId) -> bool,
    /// Seconds by (width, depth).
    pub(crate) latency: &'static [((usize, u32), f64)],
}

pub(crate) const OFFICIAL_REFERENCES: [OfficialReference; 3] = [
    OfficialReference {
        cpu: "Intel Xeon with AVX-512 and AMX",
        matches: |c| c.bf16.amx_bf16,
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
        matches: |c| c.model == "Intel(R) Xeon(R) Processor @ 2.00GHz" && !c.bf16.native(),
        latency: &[
            ((128, 2), 0.192),
            ((128, 3), 0.870),
            ((128, 4), 6.64),
            ((512, 3), 5.28),
        ],
    },
    OfficialReference {
        cpu: "AMD EPYC (family 25), AVX2, no AVX-512",
        matches: |c| c.model == "AMD EPYC" && !c.avx512f,
        latency: &[
            ((128, 2), 0.120),
            ((128, 3), 0.698),
            ((128, 4), 5.71),
            ((512, 2), 0.596),
            ((512, 3), 4.86),
        ],
    },
];

/// The reference measured on this CPU, if there is one.
pub(crate) fn official_reference(cpu: &CpuId) -> Option<&'static OfficialReference> {
    OFFICIAL_REFERENCES.iter().find(|r| (r.matches)(cpu))
}

/// Median decision latency of the official planner on this CPU, seconds, by (width, depth).
pub(crate) fn official_latency(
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

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu(model: &str, amx_bf16: bool, avx512f: bool) -> CpuId {
        CpuId {
            model: model.into(),
            bf16: CpuBf16 {
                amx_bf16,
                avx512_bf16: amx_bf16,
            },
            avx512f,
        }
    }

    #[test]
    fn each_cpu_finds_the_reference_measured_on_it_and_no_other() {
        let found = |c: &CpuId| official_reference(c).map(|r| r.cpu);
        let amx = cpu("Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz", true, true);
        assert_eq!(found(&amx), Some(OFFICIAL_REFERENCES[0].cpu));
        let avx512 = cpu("Intel(R) Xeon(R) Processor @ 2.00GHz", false, true);
        assert_eq!(found(&avx512), Some(OFFICIAL_REFERENCES[1].cpu));
        let epyc = cpu("AMD EPYC", false, false);
        assert_eq!(found(&epyc), Some(OFFICIAL_REFERENCES[2].cpu));
        assert_eq!(
            official_latency(official_reference(&epyc), 128, 3),
            Some(0.698)
        );
        assert_eq!(official_latency(official_reference(&epyc), 512, 4), None);
        // Another CPU, or the same name with other instructions, has no reference.
        assert_eq!(
            found(&cpu("AMD EPYC 9654 96-Core Processor", false, true)),
            None
        );
        assert_eq!(found(&cpu("AMD EPYC", false, true)), None);
    }
}
