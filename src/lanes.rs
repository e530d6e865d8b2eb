//! Four sub-envs at once: a lane type of four `f64`, the trigonometry of [`math`] in
//! lanes, and the true plant's RK4 step for four arms in lanes, each lane bit-identical
//! to the scalar code it mirrors (the same IEEE-754 operations in the same order; Rust
//! never fuses a multiply and an add, so a vector unit rounds as the scalar one does).
//!
//! [`BatchEnv`](crate::BatchEnv) steps groups of four consecutive sub-envs with their
//! plants in lanes (`Env::step4_unchecked`, `Sim::step_period4`: each sub-env's physics
//! step split at the plant, the rest scalar): [`rk4_plant_lanes`] is tested bit for bit
//! against [`rk4_step`](crate::plant::rk4_step) with the closure [`Sim`](crate::Sim)
//! uses, component faults included (their forces come from the scalar code at each
//! stage), and `tests/batch.rs` checks whole batches with the lanes on and off. Measured
//! on this project's machine: the plant step of four arms 2.0-2.3x four scalar steps
//! (`cargo bench --bench kernel -- plant_rk4_friction`), a batch 1.09-1.14x
//! (`cargo run --release --example lanes_gain`). The observer, the bounds and the
//! isolation bank are still scalar.
//!
//! The lane code is written once, generic over [`Lane`], and compiled for [`F64x4`]
//! (plain arrays: any CPU; the compiler vectorises little of it) and, on x86-64, for an
//! AVX2 register inside a `#[target_feature(enable = "avx2")]` function chosen at run
//! time. Every helper is `#[inline(always)]` and there are no closures on the path: a
//! closure is compiled on its own, without AVX2, and its intrinsics become calls.
//!
//! ```
//! use scara_fault::lanes::F64x4;
//! let x = F64x4([0.1, 1.0, -2.0, 100.0]);
//! let (s, c) = scara_fault::lanes::sin_cos(x);
//! for i in 0..4 {
//!     assert_eq!((s.0[i], c.0[i]), scara_fault::math::sin_cos(x.0[i]));
//! }
//! ```

use std::ops::{Add, Mul, Neg, Sub};

use nalgebra::Vector3;

use crate::faults::COULOMB_SMOOTHING;
use crate::math;
use crate::plant::{Dynamics, State};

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

/// What the lane kernels need of a four-lane type: IEEE-754 arithmetic lane by lane,
/// a blend, and the bit operations of the trigonometric quadrant. Implemented by
/// [`F64x4`] (plain arrays, any CPU) and, on x86-64, by an AVX2 register (used only
/// after run-time detection); one generic source, so both give the same bits.
pub trait Lane:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Mul<f64, Output = Self> + Neg<Output = Self>
{
    /// All lanes `x`.
    fn splat(x: f64) -> Self;
    /// From four values.
    fn load(x: [f64; 4]) -> Self;
    /// To four values.
    fn store(self) -> [f64; 4];
    /// Lane-wise division.
    fn div(self, o: Self) -> Self;
    /// Lane-wise square root.
    fn sqrt(self) -> Self;
    /// Lane `i` of `a` where `mask[i]`, else of `b`.
    fn select(mask: [bool; 4], a: Self, b: Self) -> Self;
    /// The sine and cosine from the kernel values `s`, `c` of the reduced argument and
    /// `t = x 2/pi + 1.5 2^52` (whose low bits are the quadrant).
    fn quadrant(s: Self, c: Self, t: Self) -> (Self, Self);
    /// Whether every lane is within the fast trigonometric path's range.
    fn trig_fast(self) -> bool;
}

impl Lane for F64x4 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        F64x4([x; 4])
    }
    #[inline(always)]
    fn load(x: [f64; 4]) -> Self {
        F64x4(x)
    }
    #[inline(always)]
    fn store(self) -> [f64; 4] {
        self.0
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
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! The AVX2 lane type. Its methods are `#[inline(always)]` and only ever inlined
    //! into functions compiled with `#[target_feature(enable = "avx2")]`, which are
    //! called only after `is_x86_feature_detected!("avx2")`.
    use super::Lane;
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

    impl Lane for Avx {
        #[inline(always)]
        fn splat(x: f64) -> Self {
            Avx(unsafe { _mm256_set1_pd(x) })
        }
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
        fn div(self, o: Self) -> Self {
            Avx(unsafe { _mm256_div_pd(self.0, o.0) })
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            Avx(unsafe { _mm256_sqrt_pd(self.0) })
        }
        #[inline(always)]
        fn select(mask: [bool; 4], a: Self, b: Self) -> Self {
            let m = mask.map(|x| if x { -1i64 } else { 0 });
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
    }
}

/// `(sin x, cos x)` per lane, bit-identical to [`math::sin_cos`] lane by lane.
#[inline(always)]
pub fn sin_cos<L: Lane>(x: L) -> (L, L) {
    if !x.trig_fast() {
        // Rare: a huge, infinite or NaN argument takes the scalar path's fallback.
        return scalar_sin_cos(x);
    }
    let t = x * std::f64::consts::FRAC_2_PI + L::splat(math::ROUND_MAGIC);
    let n = t - L::splat(math::ROUND_MAGIC);
    let r = ((x - n * math::PIO2_1) - n * math::PIO2_2) - n * math::PIO2_3;
    let r = r - n * math::PIO2_3T;
    L::quadrant(kernel_sin(r), kernel_cos(r), t)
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

#[inline(always)]
fn kernel_sin<L: Lane>(x: L) -> L {
    use math::{S1, S2, S3, S4, S5, S6};
    let z = x * x;
    let r = L::splat(S2) + z * (L::splat(S3) + z * (L::splat(S4) + z * (L::splat(S5) + z * S6)));
    x + z * x * (L::splat(S1) + z * r)
}

#[inline(always)]
fn kernel_cos<L: Lane>(x: L) -> L {
    use math::{C1, C2, C3, C4, C5, C6};
    let z = x * x;
    let r =
        z * (L::splat(C1) + z * (L::splat(C2) + z * (L::splat(C3) + z * (L::splat(C4) + z * (L::splat(C5) + z * C6)))));
    let hz = z * 0.5;
    let one = L::splat(1.0);
    let w = one - hz;
    w + (((one - w) - hz) + z * r)
}

/// Three joints of four lanes.
pub type Vec3x4 = [F64x4; 3];

type V3<L> = [L; 3];

#[inline(always)]
fn load3<L: Lane>(v: &Vec3x4) -> V3<L> {
    [L::load(v[0].0), L::load(v[1].0), L::load(v[2].0)]
}

#[inline(always)]
fn add3<L: Lane>(a: &V3<L>, b: &V3<L>) -> V3<L> {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
fn scale3<L: Lane>(a: &V3<L>, k: f64) -> V3<L> {
    [a[0] * k, a[1] * k, a[2] * k]
}

/// Four arms' dynamics constants (lane `i` is arm `i`).
#[derive(Clone, Copy, Debug, Default)]
pub struct DynamicsX4 {
    ac: F64x4,
    b: F64x4,
    c: F64x4,
    k: F64x4,
    inv_m3: F64x4,
    g3: F64x4,
}

impl DynamicsX4 {
    /// Gather four arms' constants.
    pub fn new(arms: [&Dynamics; 4]) -> Self {
        let lane = |f: fn(&Dynamics) -> f64| F64x4(arms.map(f));
        Self {
            ac: lane(|d| d.ac),
            b: lane(|d| d.b),
            c: lane(|d| d.c),
            k: lane(|d| d.k),
            inv_m3: lane(|d| d.inv_m3),
            g3: lane(|d| d.g3),
        }
    }
}

/// Four arms' plant inputs over one physics step: the held drive `tau_app - d` and the
/// unmodelled friction (zero in a lane without friction).
#[derive(Clone, Copy, Debug, Default)]
pub struct PlantX4 {
    /// The arms' dynamics constants.
    pub dynamics: DynamicsX4,
    /// Held drive per joint (applied torque minus disturbance).
    pub drive: Vec3x4,
    /// Viscous friction per joint.
    pub viscous: Vec3x4,
    /// Coulomb friction per joint.
    pub coulomb: Vec3x4,
    /// Lanes whose plant has friction (the others skip the term, as the scalar code does).
    pub friction: [bool; 4],
    /// Lanes whose component forces may be non-zero during the step: their forces come
    /// from the scalar callback of [`rk4_plant_lanes`] at every stage.
    pub component: [bool; 4],
}

/// The component forces of lane `i` at stage offset `s` (0, dt/2 or dt) and stage state
/// `(q, q')` (the scalar closure's `faults.component_force(t0 + s, q, q')`).
pub type ComponentForces<'a> = &'a dyn Fn(usize, f64, &Vector3<f64>, &Vector3<f64>) -> Vector3<f64>;

impl PlantX4 {
    /// Four arms' per-episode constants (dynamics, friction); the drive starts at zero
    /// and no lane is flagged for component forces ([`PlantX4::set_step`] sets both).
    pub(crate) fn gather(dynamics: [&Dynamics; 4], uncertainty: [&crate::scenario::Uncertainty; 4]) -> Self {
        let lane = |f: &dyn Fn(usize) -> f64| F64x4([0, 1, 2, 3].map(f));
        Self {
            dynamics: DynamicsX4::new(dynamics),
            drive: [F64x4::default(); 3],
            viscous: [0, 1, 2].map(|j| lane(&|i| uncertainty[i].viscous[j])),
            coulomb: [0, 1, 2].map(|j| lane(&|i| uncertainty[i].coulomb[j])),
            friction: uncertainty.map(|u| u.has_friction()),
            component: [false; 4],
        }
    }

    /// One physics step's held drives and component-force flags.
    pub(crate) fn set_step(&mut self, drive: [Vector3<f64>; 4], component: [bool; 4]) {
        self.drive = [0, 1, 2].map(|j| F64x4([0, 1, 2, 3].map(|i| drive[i][j])));
        self.component = component;
    }
}

/// [`PlantX4`] in lane type `L`.
#[derive(Clone, Copy)]
struct Plant<L> {
    ac: L,
    b: L,
    c: L,
    k: L,
    inv_m3: L,
    g3: L,
    drive: V3<L>,
    viscous: V3<L>,
    coulomb: V3<L>,
    friction: [bool; 4],
    component: [bool; 4],
}

impl<L: Lane> Plant<L> {
    #[inline(always)]
    fn new(p: &PlantX4) -> Self {
        let d = &p.dynamics;
        Self {
            ac: L::load(d.ac.0),
            b: L::load(d.b.0),
            c: L::load(d.c.0),
            k: L::load(d.k.0),
            inv_m3: L::load(d.inv_m3.0),
            g3: L::load(d.g3.0),
            drive: load3(&p.drive),
            viscous: load3(&p.viscous),
            coulomb: load3(&p.coulomb),
            friction: p.friction,
            component: p.component,
        }
    }

    /// [`Dynamics::forward_dynamics`] in lanes: `q'' = M⁻¹ (tau - V - G)`.
    #[inline(always)]
    fn forward_dynamics(&self, q: &V3<L>, qd: &V3<L>, tau: &V3<L>) -> V3<L> {
        let (s2, c2) = sin_cos(q[1]);
        let m11 = self.ac + self.b * c2;
        let m12 = self.c + self.k * c2;
        let m22 = self.c;
        let h = self.k * s2;
        let zero = L::splat(0.0);
        // V + G with the scalar code's `+ 0` (it maps -0 to +0, and the bits must agree).
        let v0 = -h * (qd[0] * 2.0 * qd[1] + qd[1] * qd[1]);
        let bias = [v0 + zero, h * qd[0] * qd[0] + zero, zero + self.g3];
        let inv_det = L::splat(1.0).div(m11 * m22 - m12 * m12);
        let x = [tau[0] - bias[0], tau[1] - bias[1], tau[2] - bias[2]];
        [(m22 * x[0] - m12 * x[1]) * inv_det, (m11 * x[1] - m12 * x[0]) * inv_det, x[2] * self.inv_m3]
    }

    /// The acceleration at stage offset `s`: the drive minus the component forces and
    /// the friction (where the lane's plant has it), through the forward dynamics.
    #[inline(always)]
    fn accel(&self, q: &V3<L>, qd: &V3<L>, s: f64, forces: ComponentForces<'_>) -> V3<L> {
        let mut comp = [L::splat(0.0); 3];
        if self.component.iter().any(|&c| c) {
            comp = component_lanes(&self.component, q, qd, s, forces);
        }
        let mut tau = self.drive;
        for j in 0..3 {
            let v = qd[j];
            let sign = v.div((v * v + L::splat(COULOMB_SMOOTHING * COULOMB_SMOOTHING)).sqrt());
            let fr = self.viscous[j] * v + self.coulomb[j] * sign;
            tau[j] = tau[j] - L::select(self.friction, comp[j] + fr, comp[j]);
        }
        self.forward_dynamics(q, qd, &tau)
    }
}

/// The scalar component forces of the flagged lanes (zero in the others, as the scalar
/// `component_force` of a set without active component faults).
#[inline(never)]
fn component_lanes<L: Lane>(flag: &[bool; 4], q: &V3<L>, qd: &V3<L>, s: f64, forces: ComponentForces<'_>) -> V3<L> {
    let (q, qd) = (q.map(L::store), qd.map(L::store));
    let mut out = [[0.0; 4]; 3];
    for i in (0..4).filter(|&i| flag[i]) {
        let f = forces(i, s, &Vector3::new(q[0][i], q[1][i], q[2][i]), &Vector3::new(qd[0][i], qd[1][i], qd[2][i]));
        for j in 0..3 {
            out[j][i] = f[j];
        }
    }
    out.map(L::load)
}

/// One RK4 step of four arms, each lane bit-identical to
/// [`rk4_step`](crate::plant::rk4_step) with `Sim`'s closure (component forces, plus
/// friction where the plant has it, subtracted from the drive; the component forces of
/// the lanes flagged in [`PlantX4::component`] from `forces`, scalar). End stops are the
/// caller's ([`apply_stops`](crate::plant::apply_stops) per lane).
pub fn rk4_plant_lanes(p: &PlantX4, s: &[State; 4], dt: f64, forces: ComponentForces<'_>) -> [State; 4] {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { rk4_avx2(p, s, dt, forces) };
        }
    }
    rk4_generic::<F64x4>(p, s, dt, forces)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn rk4_avx2(p: &PlantX4, s: &[State; 4], dt: f64, forces: ComponentForces<'_>) -> [State; 4] {
    rk4_generic::<avx2::Avx>(p, s, dt, forces)
}

#[inline(always)]
fn rk4_generic<L: Lane>(p: &PlantX4, s: &[State; 4], dt: f64, forces: ComponentForces<'_>) -> [State; 4] {
    let p = Plant::<L>::new(p);
    let (mut q, mut qd) = ([L::splat(0.0); 3], [L::splat(0.0); 3]);
    for j in 0..3 {
        q[j] = L::load([s[0].q[j], s[1].q[j], s[2].q[j], s[3].q[j]]);
        qd[j] = L::load([s[0].qd[j], s[1].qd[j], s[2].qd[j], s[3].qd[j]]);
    }
    let h2 = 0.5 * dt;
    let k1v = p.accel(&q, &qd, 0.0, forces);
    let k1q = qd;
    let q2 = add3(&q, &scale3(&k1q, h2));
    let v2 = add3(&qd, &scale3(&k1v, h2));
    let k2v = p.accel(&q2, &v2, h2, forces);
    let q3 = add3(&q, &scale3(&v2, h2));
    let v3 = add3(&qd, &scale3(&k2v, h2));
    let k3v = p.accel(&q3, &v3, h2, forces);
    let q4 = add3(&q, &scale3(&v3, dt));
    let v4 = add3(&qd, &scale3(&k3v, dt));
    let k4v = p.accel(&q4, &v4, dt, forces);
    let w = dt / 6.0;
    let dq = scale3(&add3(&add3(&add3(&k1q, &scale3(&v2, 2.0)), &scale3(&v3, 2.0)), &v4), w);
    let dv = scale3(&add3(&add3(&add3(&k1v, &scale3(&k2v, 2.0)), &scale3(&k3v, 2.0)), &k4v), w);
    let (qn, vn) = (add3(&q, &dq), add3(&qd, &dv));
    let (qn, vn) = ([qn[0].store(), qn[1].store(), qn[2].store()], [vn[0].store(), vn[1].store(), vn[2].store()]);
    [0, 1, 2, 3].map(|i| State {
        q: Vector3::new(qn[0][i], qn[1][i], qn[2][i]),
        qd: Vector3::new(vn[0][i], vn[1][i], vn[2][i]),
    })
}

/// [`sin_cos`] in AVX2 lanes (for the tests).
#[cfg(all(test, target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn sin_cos_avx2(x: [f64; 4]) -> ([f64; 4], [f64; 4]) {
    let (s, c) = sin_cos(avx2::Avx::load(x));
    (s.store(), c.store())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::faults::{Fault, FaultKind, FaultSet};
    use crate::plant::{rk4_step, ArmParams};
    use crate::scenario::Uncertainty;
    use rand::{RngExt, SeedableRng};

    #[test]
    fn lane_rk4_is_the_scalar_plant_step_bit_for_bit() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
        for round in 0..5000 {
            let arms = [0; 4].map(|_| ArmParams {
                m1: u(1.0, 3.0),
                m2: u(1.0, 3.0),
                m3: u(0.5, 2.0),
                l1: u(0.3, 0.7),
                l2: u(0.3, 0.7),
                ..ArmParams::default()
            });
            let dynamics = arms.map(|a| a.dynamics());
            let unc = [0; 4].map(|_| Uncertainty {
                viscous: Vector3::new(u(0.0, 0.5), u(0.0, 0.5), u(0.0, 2.0)),
                coulomb: Vector3::new(u(0.0, 0.3), u(0.0, 0.3), u(0.0, 1.0)),
                ..Uncertainty::default()
            });
            let friction = [0, 1, 2, 3].map(|i| (round + i) % 3 != 0);
            // Component faults (scalar forces inside the lane step) in some lanes.
            let component = [0, 1, 2, 3].map(|i| (round + i) % 2 == 0);
            let faults = [0, 1, 2, 3].map(|i| {
                if component[i] {
                    let kind = [FaultKind::Viscous, FaultKind::Coulomb][round % 2];
                    FaultSet::new(&[Fault::abrupt(kind, (round + i) % 3, u(0.5, 5.0), 0.0)]).unwrap()
                } else {
                    FaultSet::default()
                }
            });
            let states = [0; 4].map(|_| State {
                q: Vector3::new(u(-3.0, 3.0), u(-3.0, 3.0), u(0.0, 0.5)),
                // Exact zeros too: the signs of zero must agree.
                qd: Vector3::new(u(-5.0, 5.0), if round % 7 == 0 { 0.0 } else { u(-5.0, 5.0) }, u(-1.0, 1.0)),
            });
            let drive = [0; 4].map(|_| Vector3::new(u(-20.0, 20.0), u(-20.0, 20.0), u(-30.0, 30.0)));
            let lane = |f: &dyn Fn(usize) -> f64| F64x4([0, 1, 2, 3].map(f));
            let p = PlantX4 {
                dynamics: DynamicsX4::new(dynamics.each_ref()),
                drive: [0, 1, 2].map(|j| lane(&|i| drive[i][j])),
                viscous: [0, 1, 2].map(|j| lane(&|i| unc[i].viscous[j])),
                coulomb: [0, 1, 2].map(|j| lane(&|i| unc[i].coulomb[j])),
                friction,
                component,
            };
            let forces = |i: usize, s: f64, q: &Vector3<f64>, qd: &Vector3<f64>| faults[i].component_force(s, q, qd);
            let got = rk4_plant_lanes(&p, &states, 1e-3, &forces);
            let baseline = rk4_generic::<F64x4>(&p, &states, 1e-3, &forces);
            for i in 0..4 {
                // The closure of `Sim::physics_step`.
                let want = rk4_step(&states[i], 1e-3, |s, q, qd| {
                    let mut f = faults[i].component_force(s, q, qd);
                    if friction[i] {
                        f += unc[i].friction(qd);
                    }
                    dynamics[i].forward_dynamics(q, qd, &(drive[i] - f))
                });
                let bits = |s: &State| s.q.iter().chain(s.qd.iter()).map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got[i]), bits(&want), "round {round}, lane {i}");
                assert_eq!(bits(&baseline[i]), bits(&want), "round {round}, lane {i}, baseline build");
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
