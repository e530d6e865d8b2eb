//! The isolation bank's filters of four sub-envs in lanes, bit-identical lane by lane
//! to `Filters::update` of [`crate::isolation`] (the same operations in the same order;
//! the per-episode products it forms each step, such as `γ_j dt`, are formed once per
//! period here, which gives the same bits): [`FiltersX4`], the four states held in
//! lanes over a control period, and [`bank_filters_lanes`], from and to the banks with
//! a per-lane commit (the rare step in which a sub-env's observer diverged).
//! [`Sim::step_period4`](crate::Sim) runs them once the four observers have run; the
//! bank's exclusion tests, fits and decision stay scalar.

#![allow(clippy::needless_range_loop)] // small fixed-size lane loops read best indexed

use nalgebra::Vector3;

use super::{gather3, ld, sin_cos, st, sup, F64x4, Lane, V3};
use crate::faults::COULOMB_SMOOTHING;
use crate::isolation::{Filters, BOUND_CAP, ROUGHNESS_FLOOR, ROUGHNESS_WINDOW};

#[cfg(target_arch = "x86_64")]
use super::avx2::Avx;

/// Four episodes' constants of the bank's filters (lane `i` is episode `i`).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct BankX4 {
    /// The physics step (the same in every lane).
    dt: f64,
    gamma: [F64x4; 3],
    /// `γ_j dt`.
    gamma_dt: [F64x4; 3],
    /// `k γ_j` (noise factor times gain).
    sigmas_gamma: [F64x4; 3],
    /// The roughness limit `k sqrt 6 σ_j + floor`.
    limit: [F64x4; 3],
    noise_qd: [F64x4; 3],
    noise_gain: [F64x4; 3],
    /// `β dt`.
    b: F64x4,
    floor: F64x4,
}

/// One episode's constants of the bank's filters: [`Sim`](crate::Sim) builds them in
/// one place, for the scalar bank's input and for [`BankX4::gather`].
#[derive(Clone, Copy, Debug)]
pub(crate) struct BankConsts {
    /// Physics step (s).
    pub dt: f64,
    /// Observer gains `γ`.
    pub gamma: Vector3<f64>,
    /// Velocity-noise std per joint.
    pub noise_qd: Vector3<f64>,
    /// Noise factor `k`.
    pub noise_sigmas: f64,
    /// Rate `β` of the second filter stage (1/s).
    pub torque_filter: f64,
    /// Floor of the torque threshold.
    pub torque_floor: f64,
    /// The noise term's gain per joint.
    pub noise_gain: Vector3<f64>,
}

impl BankX4 {
    /// Gather four episodes' constants (their `dt` must agree).
    pub(crate) fn gather(c: [BankConsts; 4]) -> Self {
        let dt = c[0].dt;
        let lane = |f: &dyn Fn(&BankConsts) -> f64| F64x4([f(&c[0]), f(&c[1]), f(&c[2]), f(&c[3])]);
        let joint = |f: &dyn Fn(&BankConsts, usize) -> f64| [0, 1, 2].map(|j| lane(&|x| f(x, j)));
        Self {
            dt,
            gamma: joint(&|x, j| x.gamma[j]),
            gamma_dt: joint(&|x, j| x.gamma[j] * x.dt),
            sigmas_gamma: joint(&|x, j| x.noise_sigmas * x.gamma[j]),
            limit: joint(&|x, j| x.noise_sigmas * 6f64.sqrt() * x.noise_qd[j] + ROUGHNESS_FLOOR),
            noise_qd: joint(&|x, j| x.noise_qd[j]),
            noise_gain: joint(&|x, j| x.noise_gain[j]),
            b: lane(&|x| x.torque_filter * x.dt),
            floor: lane(&|x| x.torque_floor),
        }
    }
}

/// The model side of four sub-envs' physics step as the filters read it, in lanes:
/// written by [`start_bounds_lanes`](super::start_bounds_lanes) (`w0`, `a0`: the
/// torque bound and nominal acceleration at the start of the step) and
/// [`measured_lanes`](super::measured_lanes) (the rest, at the measured state), so
/// that the filters take them without a transpose.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct BankSideX4 {
    /// `M11`, `M12`, `M22`, `M33` of the nominal terms at the measured state.
    pub(crate) m: [F64x4; 4],
    /// Their `θb`, `sin q2`, `cos q2`.
    pub(crate) k: F64x4,
    pub(crate) s2: F64x4,
    pub(crate) c2: F64x4,
    pub(crate) w0: [F64x4; 3],
    pub(crate) a0: [F64x4; 3],
    pub(crate) w1: [F64x4; 3],
    pub(crate) a1: [F64x4; 3],
    /// The coupling bound's entries `[0][0]`, `[0][1]`, `[1][0]`, `[1][1]`, `[2][2]`
    /// (the others are `+0`, as `measured_lanes` writes them into `Measured`).
    pub(crate) e: [F64x4; 5],
    /// For the detection ([`DetectX4`](super::DetectX4)): the acceleration-error
    /// bounds at the start of the step and at the measured state, the nominal terms'
    /// `V + G` and `1 / det`, `1 / M33` there, the held torques and measured velocities.
    pub(crate) eta0: [F64x4; 3],
    pub(crate) eta1: [F64x4; 3],
    pub(crate) bias: [F64x4; 3],
    pub(crate) inv_det: F64x4,
    pub(crate) inv_m33: F64x4,
    pub(crate) tau: [F64x4; 3],
    pub(crate) qd: [F64x4; 3],
}

/// What the filters read of four sub-envs' physics step besides the model side: the
/// held torques and the measured states.
#[derive(Clone, Copy, Debug)]
pub(crate) struct BankStep<'a> {
    /// The model side in lanes.
    pub side: &'a BankSideX4,
    /// Held torques.
    pub tau: [&'a Vector3<f64>; 4],
    /// The nominal computed torques in them.
    pub tau0: [&'a Vector3<f64>; 4],
    /// Measured positions and velocities at the end of the step.
    pub q: [&'a Vector3<f64>; 4],
    /// See `q`.
    pub qd: [&'a Vector3<f64>; 4],
}

/// Four banks' filter states held in lanes over a control period (gathered once,
/// stepped by [`FiltersX4::step`], written back by [`FiltersX4::scatter`]): the
/// transposes between four `Filters` and lanes cost more than the filters' arithmetic,
/// so they are done once per period rather than once per physics step.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct FiltersX4(StateL<F64x4>);

impl FiltersX4 {
    /// The four banks' filter states.
    pub(crate) fn gather(f: [&Filters; 4]) -> Self {
        Self(gather::<F64x4>(f))
    }

    /// Write every field back to the four banks.
    pub(crate) fn scatter(&self, f: [&mut Filters; 4]) {
        scatter(&self.0, f, [true; 4]);
    }

    /// Write back what the scalar part of a physics step reads: the torque residual
    /// and its bound always (the torque alarm, the period's report), the roughness and
    /// the fits' regressors too if `all` (a started bank's tests and fits).
    pub(crate) fn publish(&self, f: [&mut Filters; 4], all: bool) {
        let x = &self.0;
        for (i, b) in f.into_iter().enumerate() {
            b.zeta = Vector3::new(x.zeta[0].0[i], x.zeta[1].0[i], x.zeta[2].0[i]);
            b.bound = Vector3::new(x.bound[0].0[i], x.bound[1].0[i], x.bound[2].0[i]);
            if all {
                b.rough = Vector3::new(x.rough[0].0[i], x.rough[1].0[i], x.rough[2].0[i]);
                b.phi_a = [0, 1, 2].map(|j| [0, 1, 2].map(|k| x.phi_a[j][k].0[i]));
                b.phi_c = [0, 1, 2].map(|j| [0, 1, 2].map(|k| x.phi_c[j][k].0[i]));
            }
        }
    }

    /// The four torque residuals `ζ` and their bounds.
    pub(crate) fn torque(&self) -> (&[F64x4; 3], &[F64x4; 3]) {
        (&self.0.zeta, &self.0.bound)
    }

    /// One physics step of the four filters (every lane: the four sub-envs all reached
    /// their bank).
    pub(crate) fn step(&mut self, c: &BankX4, s: BankStep<'_>) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked just above).
                return unsafe { held_avx2(c, &mut self.0, s) };
            }
        }
        held_generic::<F64x4>(c, &mut self.0, s)
    }
}

/// One physics step of four sub-envs' bank filters from and to their `Filters`; lane
/// `i`'s new state is written to `f[i]` only where `commit[i]` (a sub-env that diverged
/// in this step's observer skips its bank, as in the scalar step).
pub(crate) fn bank_filters_lanes(c: &BankX4, f: [&mut Filters; 4], s: BankStep<'_>, commit: [bool; 4]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { filters_avx2(c, f, s, commit) };
        }
    }
    filters_generic::<F64x4>(c, f, s, commit)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn filters_avx2(c: &BankX4, f: [&mut Filters; 4], s: BankStep<'_>, commit: [bool; 4]) {
    filters_generic::<Avx>(c, f, s, commit)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn held_avx2(c: &BankX4, x: &mut StateL<F64x4>, s: BankStep<'_>) {
    held_generic::<Avx>(c, x, s)
}

/// `f64::sqrt(x² + y²)` ([`crate::math::hypot`]).
#[inline(always)]
fn hypot<L: Lane>(x: L, y: L) -> L {
    (x * x + y * y).sqrt()
}

#[inline(always)]
fn smooth_sign<L: Lane>(v: L) -> L {
    v.div((v * v + L::splat(COULOMB_SMOOTHING * COULOMB_SMOOTHING)).sqrt())
}

/// The filter state of four banks in lanes.
#[derive(Clone, Copy, Debug, Default)]
struct StateL<L> {
    v_hat: V3<L>,
    eps: V3<L>,
    y: V3<L>,
    eps_prev2: V3<L>,
    rough: V3<L>,
    zeta: V3<L>,
    u_bar: V3<L>,
    u_bar2: V3<L>,
    init: V3<L>,
    bound: V3<L>,
    phi_a1: [[L; 3]; 3],
    phi_c1: [[L; 3]; 3],
    phi_a: [[L; 3]; 3],
    phi_c: [[L; 3]; 3],
}

#[inline(always)]
fn gather<L: Lane>(f: [&Filters; 4]) -> StateL<L> {
    // No closure calls a lane operation (a closure is compiled without the caller's
    // AVX2, and its intrinsics become calls).
    let mut x = StateL {
        v_hat: gather3::<L>(f.map(|x| &x.v_hat)),
        eps: gather3::<L>(f.map(|x| &x.eps)),
        y: gather3::<L>(f.map(|x| &x.y)),
        eps_prev2: gather3::<L>(f.map(|x| &x.eps_prev2)),
        rough: gather3::<L>(f.map(|x| &x.rough)),
        zeta: gather3::<L>(f.map(|x| &x.zeta)),
        u_bar: gather3::<L>(f.map(|x| &x.u_bar)),
        u_bar2: gather3::<L>(f.map(|x| &x.u_bar2)),
        init: gather3::<L>(f.map(|x| &x.init)),
        bound: gather3::<L>(f.map(|x| &x.bound)),
        phi_a1: [[L::splat(0.0); 3]; 3],
        phi_c1: [[L::splat(0.0); 3]; 3],
        phi_a: [[L::splat(0.0); 3]; 3],
        phi_c: [[L::splat(0.0); 3]; 3],
    };
    for j in 0..3 {
        for i in 0..3 {
            x.phi_a1[j][i] = L::load(f.map(|b| b.phi_a1[j][i]));
            x.phi_a[j][i] = L::load(f.map(|b| b.phi_a[j][i]));
            x.phi_c1[j][i] = L::load(f.map(|b| b.phi_c1[j][i]));
            x.phi_c[j][i] = L::load(f.map(|b| b.phi_c[j][i]));
        }
    }
    x
}

#[inline(always)]
fn scatter(s: &StateL<F64x4>, f: [&mut Filters; 4], commit: [bool; 4]) {
    let st3 = |v: &V3<F64x4>| [v[0].0, v[1].0, v[2].0];
    let (v_hat, eps, y, eps_prev2) = (st3(&s.v_hat), st3(&s.eps), st3(&s.y), st3(&s.eps_prev2));
    let (rough, zeta, u_bar, u_bar2) = (st3(&s.rough), st3(&s.zeta), st3(&s.u_bar), st3(&s.u_bar2));
    let (init, bound) = (st3(&s.init), st3(&s.bound));
    let (mut phi_a1, mut phi_a) = ([[[0.0; 4]; 3]; 3], [[[0.0; 4]; 3]; 3]);
    let (mut phi_c1, mut phi_c) = ([[[0.0; 4]; 3]; 3], [[[0.0; 4]; 3]; 3]);
    for j in 0..3 {
        for k in 0..3 {
            phi_a1[j][k] = s.phi_a1[j][k].0;
            phi_a[j][k] = s.phi_a[j][k].0;
            phi_c1[j][k] = s.phi_c1[j][k].0;
            phi_c[j][k] = s.phi_c[j][k].0;
        }
    }
    for (i, x) in f.into_iter().enumerate() {
        if !commit[i] {
            continue;
        }
        let v = |a: &[[f64; 4]; 3]| Vector3::new(a[0][i], a[1][i], a[2][i]);
        x.v_hat = v(&v_hat);
        x.eps = v(&eps);
        x.y = v(&y);
        x.eps_prev2 = v(&eps_prev2);
        x.rough = v(&rough);
        x.zeta = v(&zeta);
        x.u_bar = v(&u_bar);
        x.u_bar2 = v(&u_bar2);
        x.init = v(&init);
        x.bound = v(&bound);
        x.phi_a1 = [0, 1, 2].map(|j| [0, 1, 2].map(|k| phi_a1[j][k][i]));
        x.phi_c1 = [0, 1, 2].map(|j| [0, 1, 2].map(|k| phi_c1[j][k][i]));
        x.phi_a = [0, 1, 2].map(|j| [0, 1, 2].map(|k| phi_a[j][k][i]));
        x.phi_c = [0, 1, 2].map(|j| [0, 1, 2].map(|k| phi_c[j][k][i]));
    }
}

#[inline(always)]
fn filters_generic<L: Lane>(c: &BankX4, f: [&mut Filters; 4], s: BankStep<'_>, commit: [bool; 4]) {
    let [f0, f1, f2, f3] = f;
    let mut x = gather::<F64x4>([&*f0, &*f1, &*f2, &*f3]);
    step_generic::<L>(c, &mut x, s);
    scatter(&x, [f0, f1, f2, f3], commit);
}

#[inline(always)]
fn held_generic<L: Lane>(c: &BankX4, held: &mut StateL<F64x4>, s: BankStep<'_>) {
    step_generic::<L>(c, held, s)
}

/// The filters' arithmetic (`Filters::update`) on four lanes, on the state in memory
/// (each field loaded once and stored once: sixty lane values do not fit in registers,
/// and a copy of the whole state in and out cost more than the arithmetic).
#[inline(always)]
fn step_generic<L: Lane>(c: &BankX4, x: &mut StateL<F64x4>, s: BankStep<'_>) {
    let dt = c.dt;
    let side = s.side;
    let (m11, m12, m22, m33) = (ld::<L>(&side.m[0]), ld::<L>(&side.m[1]), ld::<L>(&side.m[2]), ld::<L>(&side.m[3]));
    let c2 = ld::<L>(&side.c2);
    let qd = gather3::<L>(s.qd);
    let eps_prev = [ld::<L>(&x.eps[0]), ld::<L>(&x.eps[1]), ld::<L>(&x.eps[2])];
    // Terms::mdot_mul(qd[1], eps).
    let r = -ld::<L>(&side.k) * ld::<L>(&side.s2) * qd[1];
    let mdot_eps = [r * (eps_prev[0] * 2.0 + eps_prev[1]), r * eps_prev[0], L::splat(0.0)];
    let mut y = [L::splat(0.0); 3];
    for j in 0..3 {
        let y0 = ld::<L>(&x.y[j]);
        y[j] = y0 - ld::<L>(&c.gamma_dt[j]) * (y0 + mdot_eps[j]);
        x.y[j] = st(y[j]);
    }
    let a0 = [ld::<L>(&side.a0[0]), ld::<L>(&side.a0[1]), ld::<L>(&side.a0[2])];
    let a1 = [ld::<L>(&side.a1[0]), ld::<L>(&side.a1[1]), ld::<L>(&side.a1[2])];
    let mut eps = [L::splat(0.0); 3];
    for j in 0..3 {
        let gamma = ld::<L>(&c.gamma[j]);
        let v_hat = ld::<L>(&x.v_hat[j]) + ((a0[j] + a1[j]) * 0.5 - gamma * eps_prev[j]) * dt;
        x.v_hat[j] = st(v_hat);
        eps[j] = v_hat - qd[j];
        x.eps[j] = st(eps[j]);
    }
    let kr = dt / ROUGHNESS_WINDOW;
    let (one, zero) = (L::splat(1.0), L::splat(0.0));
    for j in 0..3 {
        let d2 = (eps[j] - eps_prev[j] * 2.0 + ld::<L>(&x.eps_prev2[j])).abs();
        let hit = d2.select_gt(ld::<L>(&c.limit[j]), one, zero);
        let rough = ld::<L>(&x.rough[j]);
        x.rough[j] = st(rough + (hit - rough) * kr);
        x.eps_prev2[j] = st(eps_prev[j]);
    }
    // Terms::mul(eps) ∘ γ + y.
    let me = [m11 * eps[0] + m12 * eps[1], m12 * eps[0] + m22 * eps[1], m33 * eps[2]];
    let b = ld::<L>(&c.b);
    let sv = [ld::<L>(&c.noise_qd[0]), ld::<L>(&c.noise_qd[1]), ld::<L>(&c.noise_qd[2])];
    let rows = [hypot(m11 * sv[0], m12 * sv[1]), hypot(m12 * sv[0], m22 * sv[1]), m33 * sv[2]];
    let cos_q = [sin_cos(L::load([s.q[0].x, s.q[1].x, s.q[2].x, s.q[3].x])).1, c2, one];
    // W = W0 sup W1 and the coupling bound |E| (its zero entries too: 0 * inf is NaN,
    // which `min` maps to the cap, as in the scalar code).
    let w0 = [ld::<L>(&side.w0[0]), ld::<L>(&side.w0[1]), ld::<L>(&side.w0[2])];
    let w1 = [ld::<L>(&side.w1[0]), ld::<L>(&side.w1[1]), ld::<L>(&side.w1[2])];
    let w = [sup(w0[0], w1[0]), sup(w0[1], w1[1]), sup(w0[2], w1[2])];
    let tau = gather3::<L>(s.tau);
    let tau0 = gather3::<L>(s.tau0);
    let e = &side.e;
    let (z, e) = (L::splat(0.0), [ld::<L>(&e[0]), ld::<L>(&e[1]), ld::<L>(&e[2]), ld::<L>(&e[3]), ld::<L>(&e[4])]);
    let coupling = [[e[0], e[1], z], [e[2], e[3], z], [z, z, e[4]]];
    let floor = ld::<L>(&c.floor);
    for j in 0..3 {
        let k = ld::<L>(&c.gamma_dt[j]);
        let zeta_raw = me[j] * ld::<L>(&c.gamma[j]) + y[j];
        let zeta = ld::<L>(&x.zeta[j]);
        x.zeta[j] = st(zeta + b * (zeta_raw - zeta));
        let sum = coupling[j][0] * w[0] + coupling[j][1] * w[1] + coupling[j][2] * w[2];
        let u = L::splat(BOUND_CAP).min(w[j] + sum);
        let u_bar = ld::<L>(&x.u_bar[j]);
        let u_bar = u_bar + k * (u - u_bar);
        x.u_bar[j] = st(u_bar);
        let u_bar2 = ld::<L>(&x.u_bar2[j]);
        let u_bar2 = u_bar2 + b * (u_bar - u_bar2);
        x.u_bar2[j] = st(u_bar2);
        let noise = ld::<L>(&c.noise_gain[j]) * rows[j];
        let init_state = ld::<L>(&x.init[j]) * (one - k);
        x.init[j] = st(init_state);
        let init = ld::<L>(&c.sigmas_gamma[j]) * rows[j] * init_state;
        x.bound[j] = st(u_bar2 + noise + init + floor);
        let pa = [tau[j], one, tau0[j]];
        let pc = [qd[j], smooth_sign(qd[j]), cos_q[j]];
        for i in 0..3 {
            let p1 = ld::<L>(&x.phi_a1[j][i]);
            let p1 = p1 + k * (pa[i] - p1);
            x.phi_a1[j][i] = st(p1);
            let p = ld::<L>(&x.phi_a[j][i]);
            x.phi_a[j][i] = st(p + b * (p1 - p));
            let p1 = ld::<L>(&x.phi_c1[j][i]);
            let p1 = p1 + k * (pc[i] - p1);
            x.phi_c1[j][i] = st(p1);
            let p = ld::<L>(&x.phi_c[j][i]);
            x.phi_c[j][i] = st(p + b * (p1 - p));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isolation::{noise_gain, BankInput, IsolationBank};
    use crate::lanes::{measured_lanes, start_bounds_lanes, BoundX4, Measured};
    use crate::scenario::UncertaintyBounds;
    use crate::threshold::ModelBound;
    use rand::{RngExt, SeedableRng};

    fn bits(f: &Filters) -> Vec<u64> {
        let mut v: Vec<f64> = Vec::new();
        for x in [f.v_hat, f.eps, f.y, f.eps_prev2, f.rough, f.zeta, f.u_bar, f.u_bar2, f.init, f.bound] {
            v.extend(x.iter());
        }
        v.extend(f.phi_a1.concat());
        v.extend(f.phi_c1.concat());
        v.extend(f.phi_a.concat());
        v.extend(f.phi_c.concat());
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Four banks' filters stepped in lanes (held over several steps, and from and to
    /// the banks with some lanes not committed; plain arrays and AVX2) are the scalar
    /// `Filters::update` bit for bit, over random arms, boxes, gains, states and
    /// torques (zeros, huge velocities and an infinite bound included), the model side
    /// taken from the lanes that feed it in the kernel.
    #[test]
    fn lane_bank_filters_are_the_scalar_filters_bit_for_bit() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mut u = move |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
        let dt = 1e-3;
        for round in 0..300 {
            let arms = [0; 4].map(|_| crate::lanes::random_arm(&mut u));
            let boxes = [0; 4].map(|_| UncertaintyBounds {
                mass_rel: u(0.0, 0.3),
                viscous: Vector3::new(u(0.0, 0.5), u(0.0, 0.5), u(0.0, 2.0)),
                coulomb: Vector3::new(u(0.0, 0.3), u(0.0, 0.3), u(0.0, 1.0)),
                disturbance: if round % 9 == 0 {
                    Vector3::new(f64::INFINITY, 0.0, 0.0)
                } else {
                    Vector3::new(u(0.0, 0.5), u(0.0, 0.5), u(0.0, 1.0))
                },
                noise_qd: Vector3::new(u(0.0, 0.01), u(0.0, 0.01), u(0.0, 0.005)),
                ..UncertaintyBounds::default()
            });
            let bounds = [0, 1, 2, 3].map(|i| ModelBound::new(&arms[i], &boxes[i]));
            let dynamics = arms.map(|a| a.dynamics());
            let lanes = BoundX4::gather(bounds.each_ref(), dynamics.each_ref());
            let gamma = [0; 4].map(|_| Vector3::new(u(5.0, 40.0), u(5.0, 40.0), u(5.0, 40.0)));
            let (sigmas, beta, floor) = ([0; 4].map(|_| u(2.0, 5.0)), [0; 4].map(|_| u(5.0, 60.0)), u(0.0, 0.1));
            let gains = [0, 1, 2, 3].map(|i| noise_gain(sigmas[i], &gamma[i], beta[i], dt));
            let consts = [0, 1, 2, 3].map(|i| BankConsts {
                dt,
                gamma: gamma[i],
                noise_qd: boxes[i].noise_qd,
                noise_sigmas: sigmas[i],
                torque_filter: beta[i],
                torque_floor: floor,
                noise_gain: gains[i],
            });
            let c = BankX4::gather(consts);
            let mut scalar =
                [0; 4].map(|_| IsolationBank::new(&Vector3::new(u(-1.0, 1.0), u(-1.0, 1.0), 0.0), floor).filters);
            let mut held = FiltersX4::gather(scalar.each_ref());
            let mut plain = scalar;
            let mut full = scalar;
            for step in 0..40 {
                let zero = (round + step) % 13 == 0;
                let q = [0; 4].map(|_| Vector3::new(u(-4.0, 4.0), u(-4.0, 4.0), u(0.0, 0.6)));
                let qd = [0; 4].map(|_| {
                    if zero {
                        Vector3::zeros()
                    } else {
                        Vector3::new(u(-5.0, 5.0), u(-5.0, 5.0), u(-1.0, 1.0)) * if step == 7 { 1e3 } else { 1.0 }
                    }
                });
                let tau = [0; 4].map(|_| Vector3::new(u(-40.0, 40.0), u(-40.0, 40.0), u(-60.0, 60.0)));
                let tau0 = [0; 4].map(|_| Vector3::new(u(-40.0, 40.0), u(-40.0, 40.0), u(-60.0, 60.0)));
                let held_terms = [0, 1, 2, 3].map(|i| dynamics[i].terms(&q[(i + 1) % 4], &qd[(i + 2) % 4]));
                let mut side = BankSideX4::default();
                let start = start_bounds_lanes(&lanes, held_terms.each_ref(), tau.each_ref(), qd.each_ref(), &mut side);
                let mut meas = [Measured::default(); 4];
                measured_lanes(&lanes, q.each_ref(), qd.each_ref(), tau.each_ref(), &mut meas, &mut side);
                for i in 0..4 {
                    side.measured_rest(i, &mut meas[i]);
                    let [w0, a0, _] = &start[i];
                    let m = &meas[i];
                    let inp = BankInput {
                        t: step as f64 * dt,
                        dt,
                        gamma: &gamma[i],
                        terms: &m.terms,
                        a0,
                        a1: &m.a,
                        w: &w0.sup(&m.w),
                        noise_qd: &boxes[i].noise_qd,
                        noise_sigmas: sigmas[i],
                        torque_filter: beta[i],
                        torque_floor: floor,
                        noise_gain: &gains[i],
                        tau: &tau[i],
                        tau0: &tau0[i],
                        q: &q[i],
                        qd: &qd[i],
                    };
                    scalar[i].update(&inp, &m.coupling);
                }
                let st = BankStep {
                    side: &side,
                    tau: tau.each_ref(),
                    tau0: tau0.each_ref(),
                    q: q.each_ref(),
                    qd: qd.each_ref(),
                };
                held.step(&c, st);
                let mut plain_state = gather::<F64x4>(plain.each_ref());
                held_generic::<F64x4>(&c, &mut plain_state, st);
                let [p0, p1, p2, p3] = &mut plain;
                scatter(&plain_state, [p0, p1, p2, p3], [true; 4]);
                // From and to the banks, lane `step % 4` not committed (then caught up).
                let skip = step % 4;
                let commit = [0, 1, 2, 3].map(|i| i != skip);
                let before = full[skip];
                let [f0, f1, f2, f3] = &mut full;
                bank_filters_lanes(&c, [f0, f1, f2, f3], st, commit);
                assert_eq!(bits(&full[skip]), bits(&before), "round {round}, step {step}: an uncommitted lane moved");
                full[skip] = scalar[skip];
                let mut out = [scalar[0]; 4];
                let [o0, o1, o2, o3] = &mut out;
                held.scatter([o0, o1, o2, o3]);
                for i in 0..4 {
                    // An infinite disturbance bound (every ninth round) makes `0 * inf`
                    // in the coupling sum: the cap takes it, the filters stay finite.
                    let f = &scalar[i];
                    let finite = f.u_bar.iter().chain(f.u_bar2.iter()).chain(f.bound.iter()).all(|x| x.is_finite());
                    assert!(finite, "round {round}, step {step}, lane {i}: a bound filter is not finite");
                    let want = bits(&scalar[i]);
                    assert_eq!(bits(&out[i]), want, "round {round}, step {step}, lane {i}: held");
                    assert_eq!(bits(&plain[i]), want, "round {round}, step {step}, lane {i}: plain arrays");
                    if i != skip {
                        assert_eq!(bits(&full[i]), want, "round {round}, step {step}, lane {i}: from the banks");
                    }
                }
            }
        }
    }
}
