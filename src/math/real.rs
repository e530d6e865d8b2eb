//! [`Real`]: the arithmetic the kernels are written in, implemented by `f64` (one
//! sub-env) and by the lane types of `lanes` (four sub-envs at once), so that
//! each kernel has one source and every lane gives the scalar bits.
//!
//! ```
//! use scara_fault::math::Real;
//! fn norm<R: Real>(x: R, y: R) -> R {
//!     (x * x + y * y).sqrt()
//! }
//! assert_eq!(norm(3.0, 4.0), 5.0);
//! ```

use std::ops::{Add, Mul, Neg, Sub};

/// IEEE-754 arithmetic on one value or on several lanes, lane by lane: `+ - *`, negation,
/// a product with a plain `f64`, division, square root, the compare-selects of
/// [`max`](crate::math::max) and [`min`](crate::math::min), two blends and the
/// deterministic `sin_cos` of [`crate::math`]. No operation fuses a multiply and
/// an add, so every implementation rounds as `f64` does.
pub trait Real:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Mul<f64, Output = Self> + Neg<Output = Self>
{
    /// `x` in every lane.
    fn splat(x: f64) -> Self;
    /// Division.
    fn div(self, o: Self) -> Self;
    /// Square root.
    fn sqrt(self) -> Self;
    /// [`crate::math::max`]: `o` where `o > self`, else `self`.
    fn max(self, o: Self) -> Self;
    /// [`crate::math::min`]: `o` where `o < self`, else `self`.
    fn min(self, o: Self) -> Self;
    /// Absolute value (the sign bit cleared).
    fn abs(self) -> Self;
    /// `a` where `self > o` (false where either is NaN), else `b`.
    fn select_gt(self, o: Self, a: Self, b: Self) -> Self;
    /// `a` where `self >= o` (false where either is NaN), else `b`.
    fn select_ge(self, o: Self, a: Self, b: Self) -> Self;
    /// [`crate::math::sin_cos`].
    fn sin_cos(self) -> (Self, Self);
}

impl Real for f64 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn div(self, o: Self) -> Self {
        self / o
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline(always)]
    fn max(self, o: Self) -> Self {
        super::max(self, o)
    }
    #[inline(always)]
    fn min(self, o: Self) -> Self {
        super::min(self, o)
    }
    #[inline(always)]
    fn abs(self) -> Self {
        f64::abs(self)
    }
    #[inline(always)]
    fn select_gt(self, o: Self, a: Self, b: Self) -> Self {
        if self > o {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn select_ge(self, o: Self, a: Self, b: Self) -> Self {
        if self >= o {
            a
        } else {
            b
        }
    }
    #[inline(always)]
    fn sin_cos(self) -> (Self, Self) {
        super::sin_cos(self)
    }
}

/// Where a kernel keeps a value of its arithmetic `R` between steps: `f64` for `f64`,
/// the lanes' memory form for a lane type (`lanes`). A kernel over a struct
/// generic in its storage reads each field with [`Store::get`] and writes it with
/// [`Store::set`], so the one source serves a struct held in registers and four
/// structs held in memory as lanes.
pub trait Store<R>: Copy {
    /// The stored value.
    fn get(&self) -> R;
    /// Store `v`.
    fn set(&mut self, v: R);
}

impl Store<f64> for f64 {
    #[inline(always)]
    fn get(&self) -> f64 {
        *self
    }
    #[inline(always)]
    fn set(&mut self, v: f64) {
        *self = v;
    }
}

/// Three joints of a [`Real`] (one per joint, each possibly four lanes).
pub type V3<R> = [R; 3];

/// `a + b` per joint.
#[inline(always)]
pub fn add3<R: Real>(a: &V3<R>, b: &V3<R>) -> V3<R> {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a k` per joint.
#[inline(always)]
pub fn scale3<R: Real>(a: &V3<R>, k: f64) -> V3<R> {
    [a[0] * k, a[1] * k, a[2] * k]
}
