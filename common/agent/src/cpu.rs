//! What the CPU computes natively, for choosing the training precision.
//!
//! libtorch runs bfloat16 on any x86 CPU, but only AVX512-BF16 or AMX-BF16 units make it fast:
//! elsewhere it is converted to and from float32 around every operation. Measured on an AMD EPYC
//! with AVX2 and no AVX-512: one SAC update (batch 256, the paper's network, 2 threads) took
//! 7 753 ms in bf16 against 543 ms in float32 (`expo bench`; 8 316 against 634 in another run).

use settings::train::Precision;

/// Whether this CPU has bfloat16 arithmetic units (AVX512-BF16, or AMX-BF16 as the kernel's
/// flags list it: Rust cannot detect AMX on stable yet).
pub fn native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
            || std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|t| has_flag(&t, "amx_bf16"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the first CPU's "flags" line in /proc/cpuinfo lists `flag`.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
fn has_flag(cpuinfo: &str, flag: &str) -> bool {
    cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("flags")?.trim_start().strip_prefix(':'))
        .is_some_and(|f| f.split_whitespace().any(|x| x == flag))
}

/// The CPU's name as the kernel gives it ("model name" in /proc/cpuinfo), or the architecture.
pub fn model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| model_in(&t))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

fn model_in(cpuinfo: &str) -> Option<String> {
    cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name")?.trim_start().strip_prefix(':').map(|m| m.trim().to_string()))
        .filter(|m| !m.is_empty())
}

/// What `Precision::Auto` means: bfloat16 on a CPU with bfloat16 units, float32 elsewhere and
/// on CUDA (bfloat16 on a GPU is unmeasured here; ask for it with `--precision bf16`).
pub fn auto(native_bf16: bool, cuda: bool) -> Precision {
    if native_bf16 && !cuda {
        Precision::Bf16
    } else {
        Precision::F32
    }
}

/// The precision an update runs in: `Auto` resolved for this machine, a request kept. Asking
/// for bfloat16 on a CPU that emulates it is allowed, with a warning.
pub fn resolve(requested: Precision, cuda: bool) -> Precision {
    let native = native_bf16();
    match requested {
        Precision::Auto => {
            let p = auto(native, cuda);
            tracing::info!(
                "precision auto: {} ({}{})",
                p.name(),
                if cuda { "CUDA".to_string() } else { model() },
                if cuda {
                    ""
                } else if native {
                    ", native bfloat16"
                } else {
                    ", no native bfloat16"
                }
            );
            p
        }
        Precision::Bf16 if !cuda && !native => {
            tracing::warn!(
                "precision bf16 on {}, which has no bfloat16 units (AVX512-BF16, AMX): libtorch emulates it, \
                 and an update can take over ten times as long as in float32 (7 753 ms against 543 ms on an \
                 AMD EPYC with AVX2); --precision auto or f32 chooses float32 here",
                model()
            );
            requested
        }
        p => p,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_wants_bfloat16_units_and_a_cpu() {
        assert_eq!(auto(false, false), Precision::F32);
        assert_eq!(auto(true, false), Precision::Bf16);
        assert_eq!(auto(false, true), Precision::F32);
        assert_eq!(auto(true, true), Precision::F32);
    }

    #[test]
    fn the_model_name_is_read_from_cpuinfo() {
        let text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu\n";
        assert_eq!(model_in(text).as_deref(), Some("AMD EPYC 7B13"));
        assert_eq!(model_in("processor\t: 0\n"), None);
        assert_eq!(model_in("model name\t: \n"), None);
        assert!(!model().is_empty());
        let text = "model name\t: Intel Xeon\nflags\t\t: fpu avx2 amx_bf16 amx_tile\n";
        assert!(has_flag(text, "amx_bf16") && !has_flag(text, "amx"));
        assert!(!has_flag("model name\t: x\n", "amx_bf16"));
    }
}
