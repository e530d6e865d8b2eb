//! Four sub-envs at once: a lane type of four `f64`, the trigonometry of [`math`] in
//! lanes, and the drivers that run the kernels on four sub-envs: the true
//! plant's RK4 step for four arms (`plant`: [`rk4_plant_lanes`]), the model side of four
//! physics steps (`bounds`: the nominal terms at the measured state, both torque-error
//! bounds, the acceleration-error bounds, the coupling bound of the isolation bank), the
//! isolation bank's filters (`bank`) and, while no observer adapts, the detection
//! (`detect`: the observer's step, the kinematic observer, both adaptive thresholds, the
//! residual tests of the alarms, the period's residual peaks); the bank's and the
//! detection's state held in lanes over a control period.
//!
//! **One source.** None of the step's arithmetic is written here. Each kernel lives in
//! its home module, generic over [`Real`] (which `f64` implements as well as the lane
//! types): [`Dynamics::terms3`](crate::plant::Dynamics::terms3) and
//! [`rk4`](crate::plant::rk4) in `plant`, the bounds of `ModelBound<R>` and the
//! threshold and kinematic steps in `threshold`, the observer's step in `observer`, the
//! bank's `Filters::step3` in `isolation` (docs/development.md lists them). The scalar
//! step calls the `f64` instance and these drivers the lane instance, so each lane gives
//! the scalar bits by construction (the same IEEE-754 operations in the same order; Rust
//! never fuses a multiply and an add, so a vector unit rounds as the scalar one does).
//! Structs kept in lanes between steps are generic over their storage (`F64x4` in
//! memory, read and written through [`crate::math::Store`]); `lane_fields!` gathers
//! and scatters them from one field list.
//!
//! [`BatchEnv`](crate::BatchEnv) steps groups of four consecutive sub-envs this way
//! (`Env::step4_unchecked`, `Sim::step_period4`: each sub-env's physics step split at
//! the plant, at the measurement and after the observer; the controller, the sensors,
//! the adaptive laws, the alarms themselves and the bank's tests, fits and decision
//! stay scalar). The lane types are tested against `f64` operation by operation
//! ([`sin_cos`], [`exp`], `sup`, `max`/`min`), [`rk4_plant_lanes`] against
//! [`rk4_step`](crate::plant::rk4_step) with the closure [`Sim`](crate::Sim) uses,
//! the detection by four sims against four stepped alone through alarms and adaptation,
//! and `tests/batch.rs` checks whole batches with the lanes on and off, at non-default
//! settings too. Measured on this project's machine: the plant step of four arms
//! 2.0-2.3x four scalar steps (`cargo bench --bench kernel -- plant_rk4_friction`), a
//! whole batch step 1.36-1.51x the same batch with the lanes off (`cargo run --release
//! --example lanes_gain -- 1024` and `-- 64`).
//!
//! The lane instances are compiled for [`F64x4`] (plain arrays: any CPU; the compiler
//! vectorises little of it) and, on x86-64, for an AVX2 register. The choice is made
//! once per call of a whole piece of work ([`dispatch`] of a [`LaneFn`]: the lanes
//! driver's control period, `exp12`), whose body is then compiled inside one
//! `#[target_feature(enable = "avx2")]` function: the drivers and kernels here are
//! generic over [`Lane`] and `#[inline(always)]`, with no per-kernel dispatch (one
//! per kernel call cost 1542.7M instructions where one per period costs 1427.6M,
//! callgrind of `examples/batch_profile 1024 20480`). There are no closures on the
//! lane path: a closure is compiled on its own, without AVX2, and its intrinsics become
//! calls.
//!
//! Crate-internal (public only with the `internals` feature, for the criterion bench);
//! the tests below check each lane function against its scalar source bit for bit.

use std::ops::{Add, Mul, Neg, Sub};

use nalgebra::Vector3;

use crate::isolation::{FilterConsts, Filters};
use crate::math;
pub use crate::math::Real;
use crate::math::Store;
use crate::plant::{Dynamics, Terms};
use crate::threshold::ModelBound;

/// A lane value kept in memory between steps.
impl<L: Lane> Store<L> for F64x4 {
    #[inline(always)]
    fn get(&self) -> L {
        L::load(self.0)
    }
    #[inline(always)]
    fn set(&mut self, v: L) {
        self.0 = v.store();
    }
}

mod bank;
mod bounds;
mod detect;
mod plant;

pub(crate) use bank::{bank_filters_lanes, BankSideX4, BankStep, BankX4, FiltersX4};
pub(crate) use bounds::{measured_lanes, start_bounds_lanes, BoundX4, Measured};
pub(crate) use detect::{Crossed, DetectConsts, DetectState, DetectStep, DetectX4, Peaks};
pub use plant::{rk4_plant_lanes, DynamicsX4, PlantX4};

/// Four `f64` lanes (element-wise arithmetic).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[repr(C, align(32))]
pub struct F64x4(pub [f64; 4]);

impl F64x4 {
    /// All four lanes `x`.
    #[inline(always)]
    pub fn splat(x: f64) -> Self {
        Self([x; 4])
    }

    #[inline(always)]
    fn map(self, f: impl Fn(f64) -> f64) -> Self {
        Self([f(self.0[0]), f(self.0[1]), f(self.0[2]), f(self.0[3])])
    }

    #[inline(always)]
    fn zip(self, o: Self, f: impl Fn(f64, f64) -> f64) -> Self {
        Self([f(self.0[0], o.0[0]), f(self.0[1], o.0[1]), f(self.0[2], o.0[2]), f(self.0[3], o.0[3])])
    }
}

impl Add for F64x4 {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        self.zip(o, |a, b| a + b)
    }
}

impl Sub for F64x4 {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        self.zip(o, |a, b| a - b)
    }
}

impl Mul for F64x4 {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        self.zip(o, |a, b| a * b)
    }
}

impl Mul<f64> for F64x4 {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: f64) -> Self {
        self.map(|a| a * o)
    }
}

impl Neg for F64x4 {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        self.map(|a| -a)
    }
}

/// What the lane kernels need of a four-lane type beyond [`Real`]: moving four values
/// in and out, a blend by a mask, and the bit operations of the trigonometric quadrant.
/// Implemented by [`F64x4`] (plain arrays, any CPU) and, on x86-64, by an AVX2 register
/// (used only after run-time detection); one generic source, so both give the same bits.
pub trait Lane: Real {
    /// From four values.
    fn load(x: [f64; 4]) -> Self;
    /// To four values.
    fn store(self) -> [f64; 4];
    /// Lane `i` of `a` where `mask[i]`, else of `b`.
    fn select(mask: [bool; 4], a: Self, b: Self) -> Self;
    /// The sine and cosine from the kernel values `s`, `c` of the reduced argument and
    /// `t = x 2/pi + 1.5 2^52` (whose low bits are the quadrant).
    fn quadrant(s: Self, c: Self, t: Self) -> (Self, Self);
    /// Whether every lane is within the fast trigonometric path's range.
    fn trig_fast(self) -> bool;
    /// Bit `i` set where `self[i] > o[i]` (clear where either is NaN).
    fn gt(self, o: Self) -> u8;
    /// Whether every lane is finite.
    fn all_finite(self) -> bool;
    /// Whether every lane is in `[lo, hi]` (false where one is NaN).
    fn all_within(self, lo: f64, hi: f64) -> bool;
    /// `2^k` where `self = y + 1.5 2^52` holds `k = round(y)` in its low bits, for `k`
    /// in `[-1021, 1023]` (the normal powers of two [`math::exp`] scales by).
    fn pow2_round(self) -> Self;
}

impl Real for F64x4 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        F64x4([x; 4])
    }
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        self.zip(o, |a, b| a / b)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        self.map(f64::sqrt)
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        self.zip(o, crate::math::max)
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        self.zip(o, crate::math::min)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        self.map(f64::abs)
    }
    #[inline(always)]
    fn select_gt(self, o: Self, a: Self, b: Self) -> Self {
        F64x4([0, 1, 2, 3].map(|i| if self.0[i] > o.0[i] { a.0[i] } else { b.0[i] }))
    }
    #[inline(always)]
    fn select_ge(self, o: Self, a: Self, b: Self) -> Self {
        F64x4([0, 1, 2, 3].map(|i| if self.0[i] >= o.0[i] { a.0[i] } else { b.0[i] }))
    }
    #[inline(always)]
    fn sin_cos(self) -> (Self, Self) {
        sin_cos(self)
    }
}

impl Lane for F64x4 {
    #[inline(always)]
    fn load(x: [f64; 4]) -> Self {
        F64x4(x)
    }
    #[inline(always)]
    fn store(self) -> [f64; 4] {
        self.0
    }
    #[inline(always)]
    fn select(mask: [bool; 4], a: Self, b: Self) -> Self {
        F64x4([0, 1, 2, 3].map(|i| if mask[i] { a.0[i] } else { b.0[i] }))
    }
    #[inline(always)]
    fn quadrant(s: Self, c: Self, t: Self) -> (Self, Self) {
        let (mut sin, mut cos) = (F64x4::default(), F64x4::default());
        for i in 0..4 {
            let q = t.0[i].to_bits();
            let swap = (q & 1).wrapping_neg();
            let (sb, cb) = (s.0[i].to_bits(), c.0[i].to_bits());
            let (a, b) = ((sb & !swap) | (cb & swap), (cb & !swap) | (sb & swap));
            sin.0[i] = f64::from_bits(a ^ (((q >> 1) & 1) << 63));
            cos.0[i] = f64::from_bits(b ^ ((((q + 1) >> 1) & 1) << 63));
        }
        (sin, cos)
    }
    #[inline(always)]
    fn trig_fast(self) -> bool {
        self.0.iter().all(|v| v.abs() <= math::TRIG_FAST_MAX)
    }
    #[inline(always)]
    fn gt(self, o: Self) -> u8 {
        (0..4).fold(0, |m, i| m | (u8::from(self.0[i] > o.0[i]) << i))
    }
    #[inline(always)]
    fn all_finite(self) -> bool {
        self.0.iter().all(|v| v.is_finite())
    }
    #[inline(always)]
    fn all_within(self, lo: f64, hi: f64) -> bool {
        self.0.iter().all(|&v| v >= lo && v <= hi)
    }
    #[inline(always)]
    fn pow2_round(self) -> Self {
        // As math::exp forms it: k from the low 32 bits, then the exponent field.
        self.map(|t| f64::from_bits((((t.to_bits() as i64 as i32) as i64 + 1023) as u64) << 52))
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2 {
    //! The AVX2 lane type. Its methods are `#[inline(always)]` and only ever inlined
    //! into functions compiled with `#[target_feature(enable = "avx2")]`, which are
    //! called only after `is_x86_feature_detected!("avx2")`.
    use super::Lane;
    use crate::math::Real;
    use std::arch::x86_64::*;
    use std::ops::{Add, Mul, Neg, Sub};

    #[derive(Clone, Copy)]
    pub struct Avx(__m256d);

    impl Add for Avx {
        type Output = Self;
        #[inline(always)]
        fn add(self, o: Self) -> Self {
            // SAFETY (here and below): AVX2 is available (see the module doc).
            Avx(unsafe { _mm256_add_pd(self.0, o.0) })
        }
    }
    impl Sub for Avx {
        type Output = Self;
        #[inline(always)]
        fn sub(self, o: Self) -> Self {
            Avx(unsafe { _mm256_sub_pd(self.0, o.0) })
        }
    }
    impl Mul for Avx {
        type Output = Self;
        #[inline(always)]
        fn mul(self, o: Self) -> Self {
            Avx(unsafe { _mm256_mul_pd(self.0, o.0) })
        }
    }
    impl Mul<f64> for Avx {
        type Output = Self;
        #[inline(always)]
        fn mul(self, o: f64) -> Self {
            self * Avx::splat(o)
        }
    }
    impl Neg for Avx {
        type Output = Self;
        #[inline(always)]
        fn neg(self) -> Self {
            // Flip the sign bit, as scalar negation does.
            Avx(unsafe { _mm256_xor_pd(self.0, _mm256_set1_pd(-0.0)) })
        }
    }

    impl Real for Avx {
        #[inline(always)]
        fn splat(x: f64) -> Self {
            Avx(unsafe { _mm256_set1_pd(x) })
        }
        #[inline(always)]
        fn div(self, o: Self) -> Self {
            Avx(unsafe { _mm256_div_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            Avx(unsafe { _mm256_sqrt_pd(self.0) })
        }
        // `crate::math::max` / `min`: `maxpd(o, self)` is `o > self ? o : self`, lane by
        // lane (`self` where both are zero or either is NaN), as the scalar `maxsd`.
        #[inline(always)]
        fn max(self, o: Self) -> Self {
            unsafe { Avx(_mm256_max_pd(o.0, self.0)) }
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            unsafe { Avx(_mm256_min_pd(o.0, self.0)) }
        }
        #[inline(always)]
        fn abs(self) -> Self {
            Avx(unsafe { _mm256_andnot_pd(_mm256_set1_pd(-0.0), self.0) })
        }
        #[inline(always)]
        fn select_gt(self, o: Self, a: Self, b: Self) -> Self {
            // Ordered compare: false where either is NaN, as the scalar `>`.
            unsafe { Avx(_mm256_blendv_pd(b.0, a.0, _mm256_cmp_pd::<_CMP_GT_OQ>(self.0, o.0))) }
        }
        #[inline(always)]
        fn select_ge(self, o: Self, a: Self, b: Self) -> Self {
            unsafe { Avx(_mm256_blendv_pd(b.0, a.0, _mm256_cmp_pd::<_CMP_GE_OQ>(self.0, o.0))) }
        }
        #[inline(always)]
        fn sin_cos(self) -> (Self, Self) {
            super::sin_cos(self)
        }
    }

    impl Lane for Avx {
        #[inline(always)]
        fn load(x: [f64; 4]) -> Self {
            Avx(unsafe { _mm256_loadu_pd(x.as_ptr()) })
        }
        #[inline(always)]
        fn store(self) -> [f64; 4] {
            let mut out = [0.0; 4];
            unsafe { _mm256_storeu_pd(out.as_mut_ptr(), self.0) };
            out
        }
        #[inline(always)]
        fn select(mask: [bool; 4], a: Self, b: Self) -> Self {
            let m = [-(mask[0] as i64), -(mask[1] as i64), -(mask[2] as i64), -(mask[3] as i64)];
            unsafe {
                let m = _mm256_castsi256_pd(_mm256_set_epi64x(m[3], m[2], m[1], m[0]));
                Avx(_mm256_blendv_pd(b.0, a.0, m))
            }
        }
        #[inline(always)]
        fn quadrant(s: Self, c: Self, t: Self) -> (Self, Self) {
            unsafe {
                let q = _mm256_castpd_si256(t.0);
                let one = _mm256_set1_epi64x(1);
                // Odd quadrant: swap (blendv looks at the sign bit of the mask).
                let swap = _mm256_castsi256_pd(_mm256_slli_epi64::<63>(q));
                let sin = _mm256_blendv_pd(s.0, c.0, swap);
                let cos = _mm256_blendv_pd(c.0, s.0, swap);
                // Sign of the sine: bit 1 of q; of the cosine: bit 1 of q + 1.
                let sign_s = _mm256_slli_epi64::<63>(_mm256_srli_epi64::<1>(q));
                let sign_c = _mm256_slli_epi64::<63>(_mm256_srli_epi64::<1>(_mm256_add_epi64(q, one)));
                (
                    Avx(_mm256_xor_pd(sin, _mm256_castsi256_pd(sign_s))),
                    Avx(_mm256_xor_pd(cos, _mm256_castsi256_pd(sign_c))),
                )
            }
        }
        #[inline(always)]
        fn trig_fast(self) -> bool {
            unsafe {
                let abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), self.0);
                // Ordered compare: NaN lanes fail it, as in the scalar test.
                let ok = _mm256_cmp_pd::<_CMP_LE_OQ>(abs, _mm256_set1_pd(crate::math::TRIG_FAST_MAX));
                _mm256_movemask_pd(ok) == 0b1111
            }
        }
        #[inline(always)]
        fn gt(self, o: Self) -> u8 {
            // Ordered compare: false where either is NaN, as the scalar `>`.
            unsafe { _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_GT_OQ>(self.0, o.0)) as u8 }
        }
        #[inline(always)]
        fn all_within(self, lo: f64, hi: f64) -> bool {
            unsafe {
                let ge = _mm256_cmp_pd::<_CMP_GE_OQ>(self.0, _mm256_set1_pd(lo));
                let le = _mm256_cmp_pd::<_CMP_LE_OQ>(self.0, _mm256_set1_pd(hi));
                _mm256_movemask_pd(_mm256_and_pd(ge, le)) == 0b1111
            }
        }
        #[inline(always)]
        fn pow2_round(self) -> Self {
            // The low 12 bits of `bits(t) + 1023` are `k + 1023` (bits(1.5 2^52) has
            // zeros there and `k` sits in the low bits two's-complement): shifted into
            // the exponent field, the rest shifts out.
            unsafe {
                let k = _mm256_add_epi64(_mm256_castpd_si256(self.0), _mm256_set1_epi64x(1023));
                Avx(_mm256_castsi256_pd(_mm256_slli_epi64::<52>(k)))
            }
        }
        #[inline(always)]
        fn all_finite(self) -> bool {
            unsafe {
                let abs = _mm256_andnot_pd(_mm256_set1_pd(-0.0), self.0);
                // |x| <= MAX: false for an infinity and (ordered) for a NaN.
                let ok = _mm256_cmp_pd::<_CMP_LE_OQ>(abs, _mm256_set1_pd(f64::MAX));
                _mm256_movemask_pd(ok) == 0b1111
            }
        }
    }
}

/// `(sin x, cos x)` per lane, bit-identical to [`math::sin_cos`] lane by lane (the same
/// `math::reduce` and kernels; the quadrant by bit operations instead of a branch).
#[inline(always)]
pub fn sin_cos<L: Lane>(x: L) -> (L, L) {
    if !x.trig_fast() {
        // Rare: a huge, infinite or NaN argument takes the scalar path's fallback.
        return scalar_sin_cos(x);
    }
    let (r, t) = math::reduce(x);
    L::quadrant(math::kernel_sin(r), math::kernel_cos(r), t)
}

/// `e^x` per lane, bit-identical to [`math::exp`] lane by lane (the same
/// `math::exp_parts`, scaled by a normal `2^k`).
#[inline(always)]
pub fn exp<L: Lane>(x: L) -> L {
    if !x.all_within(math::EXP_FAST_LO, math::EXP_FAST_HI) {
        // Rare: an argument near or past under/overflow, or NaN: the scalar function.
        return scalar_exp(x);
    }
    let (p, t) = math::exp_parts(x);
    p * t.pow2_round()
}

#[cold]
#[inline(never)]
fn scalar_exp<L: Lane>(x: L) -> L {
    let x = x.store();
    L::load([math::exp(x[0]), math::exp(x[1]), math::exp(x[2]), math::exp(x[3])])
}

/// Work generic over the lane type, run by [`dispatch`] with the fastest one the CPU
/// has. `call` is `#[inline(always)]` in every implementation, so that all the lane
/// arithmetic it reaches is compiled inside [`dispatch`]'s AVX2 function.
pub trait LaneFn {
    /// What the work returns.
    type Out;
    /// Do the work in lane type `L`.
    fn call<L: Lane>(self) -> Self::Out;
}

/// Run `f` in AVX2 lanes where the CPU has them (checked once per call: the lanes
/// driver dispatches once per control period), else in [`F64x4`]. Both give the same
/// bits.
#[inline]
pub fn dispatch<F: LaneFn>(f: F) -> F::Out {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { dispatch_avx2(f) };
        }
    }
    f.call::<F64x4>()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn dispatch_avx2<F: LaneFn>(f: F) -> F::Out {
    f.call::<avx2::Avx>()
}

/// [`exp`] of twelve values (three AVX2 lanes where the CPU has them).
#[inline]
pub(crate) fn exp12(x: [f64; 12]) -> [f64; 12] {
    dispatch(Exp12(x))
}

struct Exp12([f64; 12]);

impl LaneFn for Exp12 {
    type Out = [f64; 12];
    #[inline(always)]
    fn call<L: Lane>(self) -> [f64; 12] {
        let x = self.0;
        let a = exp(L::load([x[0], x[1], x[2], x[3]])).store();
        let b = exp(L::load([x[4], x[5], x[6], x[7]])).store();
        let c = exp(L::load([x[8], x[9], x[10], x[11]])).store();
        [a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3], c[0], c[1], c[2], c[3]]
    }
}

#[cold]
#[inline(never)]
fn scalar_sin_cos<L: Lane>(x: L) -> (L, L) {
    let x = x.store();
    let (mut sin, mut cos) = ([0.0; 4], [0.0; 4]);
    for i in 0..4 {
        (sin[i], cos[i]) = math::sin_cos(x[i]);
    }
    (L::load(sin), L::load(cos))
}

/// A field of a struct generic over its arithmetic in its lane form: [`F64x4`] or an
/// array of such (`[F64x4; 3]`, `[[F64x4; 5]; 4]`), with its `f64` form (`One`) and its
/// form in a lane type (`In<L>`). What [`lane_fields!`] builds on.
pub(crate) trait Soa: Copy {
    /// The field of one sub-env.
    type One: Copy;
    /// The field in lane type `L`.
    type In<L: Lane>: Copy;
    /// Four sub-envs' fields, lane `i` from `x[i]`.
    fn gather(x: [&Self::One; 4]) -> Self;
    /// Into lane type `L`.
    fn load<L: Lane>(&self) -> Self::In<L>;
    /// Four sub-envs' fields straight into lane type `L`.
    fn gather_lanes<L: Lane>(x: [&Self::One; 4]) -> Self::In<L>;
    /// Lane `i` as the `i`-th sub-env's field.
    fn scatter<L: Lane>(v: &Self::In<L>) -> [Self::One; 4];
    /// Zeros in lane type `L`.
    fn zero<L: Lane>() -> Self::In<L>;
}

impl Soa for F64x4 {
    type One = f64;
    type In<L: Lane> = L;
    #[inline(always)]
    fn gather(x: [&f64; 4]) -> Self {
        F64x4([*x[0], *x[1], *x[2], *x[3]])
    }
    #[inline(always)]
    fn load<L: Lane>(&self) -> L {
        L::load(self.0)
    }
    #[inline(always)]
    fn gather_lanes<L: Lane>(x: [&f64; 4]) -> L {
        L::load([*x[0], *x[1], *x[2], *x[3]])
    }
    #[inline(always)]
    fn scatter<L: Lane>(v: &L) -> [f64; 4] {
        v.store()
    }
    #[inline(always)]
    fn zero<L: Lane>() -> L {
        L::splat(0.0)
    }
}

impl<T: Soa, const N: usize> Soa for [T; N] {
    type One = [T::One; N];
    type In<L: Lane> = [T::In<L>; N];
    #[inline(always)]
    fn gather(x: [&Self::One; 4]) -> Self {
        let mut out = [T::gather([&x[0][0], &x[1][0], &x[2][0], &x[3][0]]); N];
        for k in 1..N {
            out[k] = T::gather([&x[0][k], &x[1][k], &x[2][k], &x[3][k]]);
        }
        out
    }
    #[inline(always)]
    fn load<L: Lane>(&self) -> Self::In<L> {
        let mut out = [T::zero::<L>(); N];
        for k in 0..N {
            out[k] = self[k].load::<L>();
        }
        out
    }
    #[inline(always)]
    fn gather_lanes<L: Lane>(x: [&Self::One; 4]) -> Self::In<L> {
        let mut out = [T::zero::<L>(); N];
        for k in 0..N {
            out[k] = T::gather_lanes::<L>([&x[0][k], &x[1][k], &x[2][k], &x[3][k]]);
        }
        out
    }
    #[inline(always)]
    fn scatter<L: Lane>(v: &Self::In<L>) -> [Self::One; 4] {
        let first = T::scatter::<L>(&v[0]);
        let mut out = [[first[0]; N], [first[1]; N], [first[2]; N], [first[3]; N]];
        for k in 1..N {
            let s = T::scatter::<L>(&v[k]);
            for i in 0..4 {
                out[i][k] = s[i];
            }
        }
        out
    }
    #[inline(always)]
    fn zero<L: Lane>() -> Self::In<L> {
        [T::zero::<L>(); N]
    }
}

/// For a struct generic over its arithmetic, from its one field list: `gather` (four
/// `f64` structs into one of [`F64x4`], kept across steps), `load` (that into a lane
/// type), `gather_lanes` (four `f64` structs straight into a lane type) and `scatter`
/// (a lane struct back into four), field by field through [`Soa`]. No closure on the
/// lane path: it would be compiled without the caller's AVX2.
macro_rules! lane_fields {
    ($ty:ident { $($f:ident: $t:ty),* $(,)? }) => {
        impl $ty<$crate::lanes::F64x4> {
            /// Four structs' fields, lane `i` from `x[i]`.
            pub fn gather(x: [&$ty<f64>; 4]) -> Self {
                $ty { $($f: <$t as Soa>::gather([&x[0].$f, &x[1].$f, &x[2].$f, &x[3].$f]),)* }
            }

            /// The fields in lane type `L`.
            #[inline(always)]
            #[allow(dead_code)]
            pub(crate) fn load<L: $crate::lanes::Lane>(&self) -> $ty<L> {
                $ty { $($f: <$t as Soa>::load::<L>(&self.$f),)* }
            }
        }

        impl<L: $crate::lanes::Lane> $ty<L> {
            /// Four structs' fields in lane type `L`, lane `i` from `x[i]`.
            #[inline(always)]
            #[allow(dead_code)]
            pub(crate) fn gather_lanes(x: [&$ty<f64>; 4]) -> Self {
                $ty { $($f: <$t as Soa>::gather_lanes::<L>([&x[0].$f, &x[1].$f, &x[2].$f, &x[3].$f]),)* }
            }

            /// Lane `i` as the `i`-th `f64` struct.
            #[inline(always)]
            #[allow(dead_code)]
            pub(crate) fn scatter(&self) -> [$ty<f64>; 4] {
                $(let $f = <$t as Soa>::scatter::<L>(&self.$f);)*
                [
                    $ty { $($f: $f[0],)* },
                    $ty { $($f: $f[1],)* },
                    $ty { $($f: $f[2],)* },
                    $ty { $($f: $f[3],)* },
                ]
            }
        }
    };
}

lane_fields!(Dynamics { ac: F64x4, b: F64x4, c: F64x4, k: F64x4, m3: F64x4, inv_m3: F64x4, g3: F64x4 });
lane_fields!(ModelBound {
    dtheta: [F64x4; 4],
    grad: [[F64x4; 5]; 4],
    dp_lo: [F64x4; 5],
    dp_hi: [F64x4; 5],
    rem: [F64x4; 4],
    theta_lo: [F64x4; 4],
    theta_hi: [F64x4; 4],
    det0_lo: F64x4,
    viscous: Vec3x4,
    coulomb: Vec3x4,
    disturbance: Vec3x4,
    g: F64x4,
});
lane_fields!(Filters {
    v_hat: Vec3x4,
    eps: Vec3x4,
    y: Vec3x4,
    eps_prev2: Vec3x4,
    rough: Vec3x4,
    zeta: Vec3x4,
    u_bar: Vec3x4,
    u_bar2: Vec3x4,
    init: Vec3x4,
    bound: Vec3x4,
    phi_a1: [Vec3x4; 3],
    phi_c1: [Vec3x4; 3],
    phi_a: [Vec3x4; 3],
    phi_c: [Vec3x4; 3],
});
lane_fields!(FilterConsts {
    gamma: Vec3x4,
    gamma_dt: Vec3x4,
    sigmas_gamma: Vec3x4,
    limit: Vec3x4,
    noise_qd: Vec3x4,
    noise_gain: Vec3x4,
    b: F64x4,
    floor: F64x4,
});
lane_fields!(DetectState {
    v_hat: Vec3x4,
    e0: Vec3x4,
    filt: Vec3x4,
    q_hat: Vec3x4,
    r: Vec3x4,
    kfilt: Vec3x4,
    init: Vec3x4,
    thr: Vec3x4,
    kin_thr: Vec3x4,
});
lane_fields!(DetectConsts {
    gamma: Vec3x4,
    h: Vec3x4,
    f_hat: Vec3x4,
    thr_dt: F64x4,
    decay: Vec3x4,
    safety: F64x4,
    offset: Vec3x4,
    ldt: F64x4,
    kin_safety: F64x4,
    kin_offset: Vec3x4,
    fixed: Vec3x4,
});
lane_fields!(Peaks { residual: Vec3x4, ratio: Vec3x4, kinematic: Vec3x4, torque: Vec3x4 });
lane_fields!(Terms {
    m11: F64x4,
    m12: F64x4,
    m22: F64x4,
    m33: F64x4,
    v: Vec3x4,
    g: Vec3x4,
    s2: F64x4,
    c2: F64x4,
    k: F64x4,
    inv_det: F64x4,
    inv_m33: F64x4,
});

/// Three joints of four lanes.
pub type Vec3x4 = [F64x4; 3];

pub(crate) use crate::math::V3;

/// A lane value from its memory form.
#[inline(always)]
pub(crate) fn ld<L: Lane>(x: &F64x4) -> L {
    L::load(x.0)
}

/// A lane value into its memory form.
#[inline(always)]
pub(crate) fn st<L: Lane>(v: L) -> F64x4 {
    F64x4(v.store())
}

/// Three joint lanes into their memory form.
#[inline(always)]
pub(crate) fn store3<L: Lane>(v: &V3<L>) -> Vec3x4 {
    [st(v[0]), st(v[1]), st(v[2])]
}

/// Four vectors as three joint lanes (no closure: it would be compiled without the
/// caller's AVX2).
#[inline(always)]
pub(crate) fn gather3<L: Lane>(v: [&Vector3<f64>; 4]) -> V3<L> {
    [
        L::load([v[0].x, v[1].x, v[2].x, v[3].x]),
        L::load([v[0].y, v[1].y, v[2].y, v[3].y]),
        L::load([v[0].z, v[1].z, v[2].z, v[3].z]),
    ]
}

/// nalgebra's `sup` of two vectors, lane by lane: `a` where `a >= b`, else `b` (not
/// `f64::max`: a NaN in `b` wins, a NaN in `a` loses).
#[inline(always)]
pub(crate) fn sup<L: Lane>(a: L, b: L) -> L {
    a.select_ge(b, a, b)
}

/// Three joint lanes from their memory form.
#[inline(always)]
pub(crate) fn load3<L: Lane>(v: &Vec3x4) -> V3<L> {
    [L::load(v[0].0), L::load(v[1].0), L::load(v[2].0)]
}

/// [`sup`] in AVX2 lanes (for the tests).
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn sup_avx2(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    sup(avx2::Avx::load(a), avx2::Avx::load(b)).store()
}

/// [`sin_cos`] in AVX2 lanes (for the tests).
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn sin_cos_avx2(x: [f64; 4]) -> ([f64; 4], [f64; 4]) {
    let (s, c) = sin_cos(avx2::Avx::load(x));
    (s.store(), c.store())
}

/// A random arm for the lane tests (masses and lengths drawn by `u(lo, hi)`, in this
/// order), the same draw in every module's test.
#[cfg(test)]
pub(crate) fn random_arm(u: &mut impl FnMut(f64, f64) -> f64) -> crate::plant::ArmParams {
    crate::plant::ArmParams {
        m1: u(0.5, 3.0),
        m2: u(0.5, 3.0),
        m3: u(0.2, 2.0),
        l1: u(0.3, 1.2),
        l2: u(0.3, 1.0),
        ..crate::plant::ArmParams::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// Every lane of [`exp`] and [`exp12`] (plain arrays and, where the CPU has it,
    /// AVX2) is `math::exp` bit for bit, over the whole range the kernel uses and past
    /// both ends of the fast path (the scalar fallback), NaN and infinities included.
    #[test]
    fn lane_exp_is_the_scalar_exp_bit_for_bit() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let special = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -745.2, -708.0, -707.9, 709.0, 709.5, 710.0, 0.0];
        for k in 0..200_000 {
            let scale = [1.0, 30.0, 300.0, 760.0][k % 4];
            let mut x = [0.0; 12];
            for v in x.iter_mut() {
                *v = (rng.random::<f64>() * 2.0 - 1.0) * scale;
            }
            if k % 97 == 0 {
                x[k % 12] = special[(k / 97) % special.len()];
            }
            let want = x.map(|v| math::exp(v).to_bits());
            assert_eq!(exp12(x).map(f64::to_bits), want, "x = {x:?}");
            assert_eq!(Exp12(x).call::<F64x4>().map(f64::to_bits), want, "plain lanes, x = {x:?}");
        }
    }

    /// [`sup`] (plain arrays and, where the CPU has it, AVX2) is nalgebra's `sup` bit
    /// for bit, NaNs, infinities and signed zeros in either operand.
    #[test]
    fn lane_sup_is_nalgebras_sup() {
        let vals = [0.0, -0.0, 1.0, -1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 2.5e-310];
        for &a in &vals {
            for &b in &vals {
                let want = nalgebra::Vector1::new(a).sup(&nalgebra::Vector1::new(b))[0].to_bits();
                let (x, y) = (F64x4([a, b, a, b]), F64x4([b, a, b, a]));
                let got = sup(x, y).0;
                assert_eq!(got[0].to_bits(), want, "sup({a}, {b})");
                assert_eq!(got[2].to_bits(), want, "sup({a}, {b})");
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2.
                    let got = unsafe { sup_avx2(x.0, y.0) };
                    assert_eq!(got[0].to_bits(), want, "AVX2 sup({a}, {b})");
                }
            }
        }
    }

    #[test]
    fn lane_sin_cos_is_the_scalar_sin_cos_bit_for_bit() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for k in 0..200_000 {
            let scale = [1.0, 10.0, 1e3, 2e5][k % 4];
            let x = F64x4([0; 4].map(|_| (rng.random::<f64>() * 2.0 - 1.0) * scale));
            let (s, c) = sin_cos(x);
            #[cfg(target_arch = "x86_64")]
            // SAFETY: only called when the CPU has AVX2.
            let avx = std::arch::is_x86_feature_detected!("avx2").then(|| unsafe { sin_cos_avx2(x.0) });
            for i in 0..4 {
                let (es, ec) = math::sin_cos(x.0[i]);
                let want = (es.to_bits(), ec.to_bits());
                assert_eq!((s.0[i].to_bits(), c.0[i].to_bits()), want, "x = {}", x.0[i]);
                #[cfg(target_arch = "x86_64")]
                if let Some((s, c)) = avx {
                    assert_eq!((s[i].to_bits(), c[i].to_bits()), want, "AVX2, x = {}", x.0[i]);
                }
            }
        }
        // A NaN, an infinity or a huge argument in one lane takes the scalar fallback
        // without changing the others.
        let x = F64x4([f64::NAN, f64::INFINITY, -0.0, 1e300]);
        let (s, c) = sin_cos(x);
        assert!(s.0[0].is_nan() && s.0[1].is_nan() && c.0[1].is_nan());
        for i in 2..4 {
            let (es, ec) = math::sin_cos(x.0[i]);
            assert_eq!((s.0[i].to_bits(), c.0[i].to_bits()), (es.to_bits(), ec.to_bits()));
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            let (sa, ca) = unsafe { sin_cos_avx2(x.0) };
            assert!(sa[0].is_nan() && sa[1].is_nan() && ca[1].is_nan());
            assert_eq!(
                sa[2..].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                s.0[2..].iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
            assert_eq!(
                ca[2..].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                c.0[2..].iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
    }
}
