//! Small numeric kernels shared by the fused ops: a vectorisable `exp` and a dispatch macro
//! that compiles a kernel body once more with AVX2+FMA and picks it at run time.

/// `e^x` by range reduction and a degree-6 polynomial (Cephes `expf` coefficients), written
/// without branches or libm calls so loops over it vectorise. Relative error < 2e-7 on
/// [-87, 88]; inputs outside are clamped.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // max/min (not clamp) so NaN maps to -87: `n` below is then always finite and in range.
    #[allow(clippy::manual_clamp)] // clamp keeps NaN; this maps it to -87
    let x = x.max(-87.0).min(88.0);
    let n = (x * LOG2E + 0.5).floor();
    // mul_add: one FMA each under the AVX2/AVX-512 builds (Rust never contracts a*b+c itself).
    let f = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let p = 1.987_569_1e-4_f32;
    let p = p.mul_add(f, 1.398_199_9e-3);
    let p = p.mul_add(f, 8.333_452e-3);
    let p = p.mul_add(f, 4.166_579_6e-2);
    let p = p.mul_add(f, 1.666_666_5e-1);
    let p = p.mul_add(f, 0.5);
    let e = (p * f).mul_add(f, f + 1.0);
    // 2^n through the exponent bits. `as i32` would add a scalar NaN/saturation check per
    // lane; n is finite and in [-126, 128) here.
    // SAFETY: n is finite and within i32 range (x was clamped to [-87, 88] above).
    let ni = unsafe { n.to_int_unchecked::<i32>() };
    e * f32::from_bits(((ni + 127) as u32) << 23)
}

/// Logistic sigmoid on top of [`exp`].
///
/// Both use `mul_add`: call them only from `multiversion!` kernels (one FMA each with
/// AVX2/AVX-512; a libm call in the pre-AVX2 fallback build).
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `multiversion!(fn name(args) -> T { body })` defines `name`, which runs `body` compiled for
/// AVX-512F, or AVX2+FMA, when the CPU has them and the baseline build otherwise.
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn inner($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
                fn avx512($($arg: $ty),*) $(-> $ret)? { inner($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) $(-> $ret)? { inner($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                {
                    // SAFETY: the CPU supports the features `avx512` was compiled with.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the CPU supports the features `avx2` was compiled with.
                    return unsafe { avx2($($arg),*) };
                }
            }
            inner($($arg),*)
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests {
    #[test]
    fn exp_matches_std_over_the_range_used() {
        let mut worst = 0.0f32;
        let mut x = -80.0f32;
        while x < 80.0 {
            let rel = ((super::exp(x) - x.exp()) / x.exp()).abs();
            worst = worst.max(rel);
            x += 0.013;
        }
        assert!(worst < 5e-7, "worst relative error {worst}");
        assert_eq!(super::exp(-1000.0), super::exp(-87.0));
        assert!(super::exp(f32::NAN).is_finite());
    }

    #[test]
    fn sigmoid_is_symmetric() {
        for x in [-9.0f32, -1.0, 0.0, 0.5, 7.0] {
            let s = super::sigmoid(x) + super::sigmoid(-x);
            assert!((s - 1.0).abs() < 1e-6);
        }
    }
}
