//! Deterministic elementary functions for the hot path: `sin`, `cos`, `sin_cos` and
//! `exp` built from IEEE-754 `+ - * /` only (no fused multiply-add, no call into the
//! platform's libm), a standard-normal sampler built on them, and `max` / `min` /
//! `clamp` as single compare-selects.
//!
//! Why: the platform libm is not specified bit for bit (glibc, musl, macOS and the
//! FMA/non-FMA code paths of one glibc may round differently), so trajectories that
//! call it are reproducible only on the machine that made them. Everything the kernel
//! computes per step goes through this module, so a seed gives the same bits on every
//! x86-64 and aarch64 machine (`tests/golden.rs` pins them). The functions are also
//! faster than glibc's: no multi-precision fallback, no `errno`, inlined.
//!
//! Accuracy (`tests` below, against the platform libm): `sin`/`cos` within 1.2e-16
//! absolute and 2 ulp relative (away from their zeros) for `|x| <= 1e5` (Cody-Waite
//! reduction by `pi/2` in three parts, fdlibm's kernel polynomials on `[-pi/4, pi/4]`);
//! larger arguments go to the
//! `libm` crate (a pure-Rust port of musl, equally deterministic). `exp` within 2 ulp
//! (degree-13 polynomial on `|r| <= ln2/2`, exact scaling by `2^k`).
//!
//! ```
//! use scara_fault::math;
//! let (s, c) = math::sin_cos(0.5);
//! assert!((s - 0.5f64.sin()).abs() < 1e-16 && (c - 0.5f64.cos()).abs() < 1e-16);
//! assert!((math::exp(1.0) / std::f64::consts::E - 1.0).abs() < 3e-16);
//! ```

// The constants are fdlibm's, digit for digit (more digits than a double holds).
#![allow(clippy::excessive_precision)]

mod normal;
mod phasor;
mod real;
mod ziggurat_tables;

pub(crate) use phasor::Phasor3;

pub use normal::standard_normal;
pub use real::{add3, scale3, Real, Store, V3};

/// The larger of `a` and `b` in one compare-select (x86's `maxsd`): `b` where `b > a`,
/// else `a`. It is [`f64::max`] bit for bit but where `a` is NaN (then NaN comes out;
/// `f64::max` gives `b`) and for `+0` against `-0` (Rust leaves that choice open to
/// both); `f64::max`'s NaN fix-up costs several dependent instructions on x86-64
/// without AVX, which the bounds pay a dozen times per call. `lanes`' `max`
/// is this one lane by lane.
///
/// ```
/// use scara_fault::math::{max, min};
/// assert_eq!((max(1.0, 2.0), max(2.0, f64::NAN), min(1.0, 2.0)), (2.0, 2.0, 1.0));
/// assert!(max(f64::NAN, 2.0).is_nan());
/// ```
#[inline(always)]
pub fn max(a: f64, b: f64) -> f64 {
    if b > a {
        b
    } else {
        a
    }
}

/// The smaller of `a` and `b` in one compare-select (x86's `minsd`): `b` where `b < a`,
/// else `a`; [`f64::min`] but where `a` is NaN or both are zeros ([`max`]).
#[inline(always)]
pub fn min(a: f64, b: f64) -> f64 {
    if b < a {
        b
    } else {
        a
    }
}

/// `x` clamped to `[lo, hi]` as [`f64::clamp`] bit for bit (NaN stays NaN), in two
/// compare-selects and without `f64::clamp`'s check that `lo <= hi` (a panic path in
/// the hot loop; the callers' bounds are validated at construction).
#[inline(always)]
pub fn clamp(x: f64, lo: f64, hi: f64) -> f64 {
    min(max(x, lo), hi)
}

/// `1.5 * 2^52`: adding and subtracting it rounds a `|v| < 2^51` to the nearest integer
/// (ties to even), and the low mantissa bits of the sum hold that integer.
pub(crate) const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

/// Largest `|x|` the fast trigonometric path accepts.
pub(crate) const TRIG_FAST_MAX: f64 = 1e5;

// pi/2 in three pieces of 33 significant bits (fdlibm's pio2_1, pio2_2, pio2_3): each
// `n * PIO2_k` is exact for |n| < 2^20.
pub(crate) const PIO2_1: f64 = 1.570_796_326_734_125_614_17e0;
pub(crate) const PIO2_2: f64 = 6.077_100_506_303_965_976_6e-11;
pub(crate) const PIO2_3: f64 = 2.022_266_248_711_166_455_8e-21;
pub(crate) const PIO2_3T: f64 = 8.478_427_660_368_899_569_97e-32;

// fdlibm's __kernel_sin / __kernel_cos on [-pi/4, pi/4].
pub(crate) const S1: f64 = -1.666_666_666_666_663_243_48e-01;
pub(crate) const S2: f64 = 8.333_333_333_322_489_461_24e-03;
pub(crate) const S3: f64 = -1.984_126_982_985_794_931_34e-04;
pub(crate) const S4: f64 = 2.755_731_370_707_006_767_89e-06;
pub(crate) const S5: f64 = -2.505_076_025_340_686_341_95e-08;
pub(crate) const S6: f64 = 1.589_690_995_211_550_102_21e-10;
pub(crate) const C1: f64 = 4.166_666_666_666_660_190_37e-02;
pub(crate) const C2: f64 = -1.388_888_888_887_410_957_49e-03;
pub(crate) const C3: f64 = 2.480_158_728_947_672_941_78e-05;
pub(crate) const C4: f64 = -2.755_731_435_139_066_330_35e-07;
pub(crate) const C5: f64 = 2.087_572_321_298_174_827_90e-09;
pub(crate) const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// Reduce `x` to `r` in about `[-pi/4, pi/4]` with `x = n pi/2 + r`; returns `(r, t)`,
/// `t = x 2/pi + ROUND_MAGIC`, whose low mantissa bits hold `n` (the quadrant). Written
/// once for `f64` and the lanes (as are the two kernels and [`exp_parts`]).
#[inline(always)]
pub(crate) fn reduce<R: Real>(x: R) -> (R, R) {
    let t = x * std::f64::consts::FRAC_2_PI + R::splat(ROUND_MAGIC);
    let n = t - R::splat(ROUND_MAGIC);
    let r = ((x - n * PIO2_1) - n * PIO2_2) - n * PIO2_3;
    (r - n * PIO2_3T, t)
}

/// `(r, n mod 4)` of [`reduce`].
#[inline(always)]
fn reduce_quadrant(x: f64) -> (f64, u64) {
    let (r, t) = reduce(x);
    (r, t.to_bits() & 3)
}

/// fdlibm's `__kernel_sin` on `[-pi/4, pi/4]`.
#[inline(always)]
pub(crate) fn kernel_sin<R: Real>(x: R) -> R {
    let z = x * x;
    let r = R::splat(S2) + z * (R::splat(S3) + z * (R::splat(S4) + z * (R::splat(S5) + z * S6)));
    x + z * x * (R::splat(S1) + z * r)
}

/// fdlibm's `__kernel_cos` on `[-pi/4, pi/4]`.
#[inline(always)]
pub(crate) fn kernel_cos<R: Real>(x: R) -> R {
    let z = x * x;
    let r =
        z * (R::splat(C1) + z * (R::splat(C2) + z * (R::splat(C3) + z * (R::splat(C4) + z * (R::splat(C5) + z * C6)))));
    let hz = z * 0.5;
    let one = R::splat(1.0);
    let w = one - hz;
    w + (((one - w) - hz) + z * r)
}

/// `(sin x, cos x)`.
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    if x.abs() <= TRIG_FAST_MAX {
        let (r, q) = reduce_quadrant(x);
        let (s, c) = (kernel_sin(r), kernel_cos(r));
        match q {
            0 => (s, c),
            1 => (c, -s),
            2 => (-s, -c),
            _ => (-c, s),
        }
    } else {
        // Also NaN and infinities (NaN, as libm gives).
        (libm::sin(x), libm::cos(x))
    }
}

/// `sin x`.
#[inline(always)]
pub fn sin(x: f64) -> f64 {
    if x.abs() <= TRIG_FAST_MAX {
        let (r, q) = reduce_quadrant(x);
        match q {
            0 => kernel_sin(r),
            1 => kernel_cos(r),
            2 => -kernel_sin(r),
            _ => -kernel_cos(r),
        }
    } else {
        libm::sin(x)
    }
}

/// `cos x`.
#[inline(always)]
pub fn cos(x: f64) -> f64 {
    if x.abs() <= TRIG_FAST_MAX {
        let (r, q) = reduce_quadrant(x);
        match q {
            0 => kernel_cos(r),
            1 => -kernel_sin(r),
            2 => -kernel_cos(r),
            _ => kernel_sin(r),
        }
    } else {
        libm::cos(x)
    }
}

pub(crate) const LOG2_E: f64 = std::f64::consts::LOG2_E;
// ln 2 in two pieces (fdlibm's ln2HI, ln2LO): k * LN2_HI is exact for |k| < 2^11.
pub(crate) const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-01;
pub(crate) const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
/// `1 / n!` for `n = 0..=13`: [`exp`]'s Taylor coefficients (and the lanes' `exp`).
pub(crate) const INV_FACT: [f64; 14] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
];
/// Where [`exp`] takes its main path (a normal `2^k` with `k` in `[-1021, 1023]`):
/// `x` in `[EXP_FAST_LO, EXP_FAST_HI]` is inside it (the lanes' `exp` checks this).
pub(crate) const EXP_FAST_LO: f64 = -708.0;
pub(crate) const EXP_FAST_HI: f64 = 709.0;
/// Above this `exp` overflows to infinity.
const EXP_MAX: f64 = 709.782_712_893_384;
/// Below this `exp` underflows to zero.
const EXP_MIN: f64 = -745.133_219_101_941_1;

/// [`exp`]'s main path before its scaling: `(p, t)` with `e^x = p 2^k`, `t = x log2 e +
/// ROUND_MAGIC` holding `k = round(x log2 e)` in its low bits. `r = x - k ln 2` by
/// Cody-Waite in two parts, then the Taylor series to `r^13 / 13!` (truncation < 2e-18
/// for `|r| <= ln2/2`) by Estrin's scheme.
#[inline(always)]
pub(crate) fn exp_parts<R: Real>(x: R) -> (R, R) {
    let t = x * LOG2_E + R::splat(ROUND_MAGIC);
    let kf = t - R::splat(ROUND_MAGIC);
    let r = (x - kf * LN2_HI) - kf * LN2_LO;
    let (r2, c) = (r * r, &INV_FACT);
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let p01 = R::splat(c[0]) + r;
    let p23 = R::splat(c[2]) + r * c[3];
    let p45 = R::splat(c[4]) + r * c[5];
    let p67 = R::splat(c[6]) + r * c[7];
    let p89 = R::splat(c[8]) + r * c[9];
    let pab = R::splat(c[10]) + r * c[11];
    let pcd = R::splat(c[12]) + r * c[13];
    let p0_3 = p01 + r2 * p23;
    let p4_7 = p45 + r2 * p67;
    let p8_b = p89 + r2 * pab;
    let p8_d = p8_b + r4 * pcd;
    (p0_3 + r4 * p4_7 + r8 * p8_d, t)
}

/// `e^x`.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    if x.is_nan() {
        return x;
    }
    if x <= EXP_MIN {
        return 0.0;
    }
    if x > EXP_MAX {
        return f64::INFINITY;
    }
    let (p, t) = exp_parts(x);
    let k = (t.to_bits() as i64 as i32) as i64; // the low 32 bits hold round(x log2 e)
    if k >= -1021 {
        // 2^k as a normal number (k <= 1024 here; 2^1024 is represented as 2 * 2^1023).
        if k <= 1023 {
            p * f64::from_bits(((k + 1023) as u64) << 52)
        } else {
            p * 2.0 * f64::from_bits(((k - 1 + 1023) as u64) << 52)
        }
    } else {
        // Subnormal result: scale in two exact steps, the last one rounding once.
        p * f64::from_bits(((k + 1000 + 1023) as u64) << 52) * f64::from_bits(((1023 - 1000) as u64) << 52)
    }
}

/// `sqrt(x² + y²)` for the moderate magnitudes of the kernel (no overflow guard).
#[inline(always)]
pub fn hypot<R: Real>(x: R, y: R) -> R {
    (x * x + y * y).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulp(x: f64) -> f64 {
        let a = x.abs();
        f64::from_bits(a.to_bits() + 1) - a
    }

    fn grid(lo: f64, hi: f64, n: usize) -> impl Iterator<Item = f64> {
        (0..=n).map(move |i| lo + (hi - lo) * i as f64 / n as f64)
    }

    #[test]
    fn trig_matches_libm_over_the_range_used() {
        let mut worst: f64 = 0.0;
        for x in grid(-100.0, 100.0, 2_000_003).chain(grid(-1e5, 1e5, 200_003)).chain(grid(-1e-3, 1e-3, 10_001)) {
            let (s, c) = sin_cos(x);
            assert_eq!(s.to_bits(), sin(x).to_bits(), "sin_cos and sin differ at {x}");
            assert_eq!(c.to_bits(), cos(x).to_bits(), "sin_cos and cos differ at {x}");
            let (es, ec) = ((s - x.sin()).abs(), (c - x.cos()).abs());
            // Absolute error against libm: at most one ulp of 1 (half of it is libm's own).
            assert!(es <= 1.2e-16 && ec <= 1.2e-16, "x = {x}: sin err {es:e}, cos err {ec:e}");
            // Relative error away from the zeros: a few ulp.
            if x.sin().abs() > 0.1 {
                worst = worst.max(es / ulp(x.sin()));
            }
            if x.cos().abs() > 0.1 {
                worst = worst.max(ec / ulp(x.cos()));
            }
        }
        assert!(worst <= 2.0, "worst error {worst} ulp");
    }

    #[test]
    fn trig_special_values() {
        assert_eq!(sin(0.0), 0.0);
        assert_eq!(cos(0.0), 1.0);
        assert!(sin(f64::NAN).is_nan() && cos(f64::INFINITY).is_nan());
        let big = 3.0e7;
        assert_eq!(sin(big), libm::sin(big));
        assert!((sin(1e-300) - 1e-300).abs() == 0.0);
    }

    #[test]
    fn exp_matches_libm() {
        let mut worst: f64 = 0.0;
        for x in grid(-745.0, 709.7, 3_000_001).chain(grid(-2.0, 2.0, 400_001)) {
            let (a, b) = (exp(x), x.exp());
            if b >= f64::MIN_POSITIVE {
                worst = worst.max((a - b).abs() / ulp(b));
            } else {
                assert!((a - b).abs() <= f64::from_bits(1) * 2.0, "subnormal exp({x}) = {a:e}, libm {b:e}");
            }
        }
        assert!(worst <= 2.0, "worst exp error {worst} ulp");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(800.0), f64::INFINITY);
        assert_eq!(exp(-800.0), 0.0);
        assert_eq!(exp(f64::NEG_INFINITY), 0.0);
        assert!(exp(f64::NAN).is_nan());
        assert!(exp(709.78).is_finite());
    }
}
