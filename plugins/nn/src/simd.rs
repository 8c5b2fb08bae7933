//! Element-wise helpers compiled for the widest SIMD the CPU has, chosen at run time.
//!
//! A function written with [`dispatch!`] is compiled three times: for AVX-512, for AVX2+FMA
//! and for the baseline; the first the CPU supports runs. The bodies are plain loops that
//! LLVM vectorises; [`exp`] is a polynomial so that loops calling it vectorise too (the C
//! library's `expf` does not).

/// Defines `fn name(args)` with its body compiled per instruction set (see the module doc).
macro_rules! dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident : $t:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $ret)? {
            #[inline(always)]
            fn imp($($a: $t),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn v4($($a: $t),*) $(-> $ret)? { imp($($a),*) }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($a: $t),*) $(-> $ret)? { imp($($a),*) }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features `v4` was compiled for.
                    return unsafe { v4($($a),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has the features `v3` was compiled for.
                    return unsafe { v3($($a),*) };
                }
            }
            imp($($a),*)
        }
    };
}
pub(crate) use dispatch;

dispatch! {
    /// The sum of `v` (f32 partial sums over blocks of 16 lanes, added up in f64).
    pub(crate) fn sum(v: &[f32]) -> f64 {
        let mut total = 0f64;
        for block in v.chunks(4096) {
            let mut acc = [0f32; 16];
            let mut it = block.chunks_exact(16);
            for c in &mut it {
                for (a, x) in acc.iter_mut().zip(c) {
                    *a += x;
                }
            }
            let tail: f32 = it.remainder().iter().sum();
            total += acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64;
        }
        total
    }
}

/// `e^x` to about 2 ulp over the float range (clamped to [-87, 88]; NaN stays NaN), as
/// arithmetic only, so that loops calling it vectorise.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting it rounds to an integer
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + MAGIC;
    let n = shifted - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r / 5040.0))))));
    // The integer `n` is the low mantissa bits of `shifted`: read it from the bits rather
    // than with `n as i32`, whose saturating conversion does not vectorise.
    let ni = (shifted.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    p * f32::from_bits((ni.wrapping_add(127) as u32) << 23)
}

/// The logistic function.
#[inline(always)]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh(x)` (absolute error below 1e-7).
#[inline(always)]
pub(crate) fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (1.0 + exp(2.0 * x))
}

#[cfg(test)]
mod tests {
    use super::*;

    dispatch! {
        fn exps(x: &[f32], out: &mut [f32]) {
            for (o, &v) in out.iter_mut().zip(x) {
                *o = exp(v);
            }
        }
    }

    #[test]
    fn exp_sigmoid_and_tanh_are_accurate() {
        let xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.045).collect();
        let mut out = vec![0.0; xs.len()];
        exps(&xs, &mut out);
        for (&x, &e) in xs.iter().zip(&out) {
            let want = (x as f64).exp();
            let clamped = (x.clamp(-87.0, 88.0) as f64).exp();
            assert!(
                ((e as f64 - clamped) / clamped).abs() < 4e-7,
                "exp({x}) = {e}, want {want}"
            );
            let s = sigmoid(x) as f64;
            assert!((s - 1.0 / (1.0 + (-x as f64).exp())).abs() < 2e-7, "sigmoid({x}) = {s}");
            let t = tanh(x) as f64;
            assert!((t - (x as f64).tanh()).abs() < 2e-7, "tanh({x}) = {t}");
        }
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(tanh(100.0), 1.0);
        assert_eq!(tanh(-100.0), -1.0);
        assert!(exp(-100.0) < 1e-37 && exp(100.0) > 1e38);
    }
}
