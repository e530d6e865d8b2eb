//! The model side of four sub-envs' physics steps in lanes: the nominal terms at the
//! measured state ([`Dynamics::terms`]), the torque-error bound `W` and the nominal
//! acceleration ([`ModelBound::torque_bound`]), the acceleration bound `η̄`
//! ([`ModelBound::eta_from_torque`]) and the coupling bound `|E|`
//! ([`ModelBound::coupling_bound`]), each lane bit-identical to the scalar function
//! (the same operations in the same order, `f64::max` / `f64::min` as x86-64 lowers
//! them). [`Sim::step_period4`](crate::Sim) calls [`start_bounds_lanes`] at the start of
//! a physics step and [`measured_lanes`] once the sensors have been read.

use nalgebra::Vector3;

use super::{gather3, st, store3, BankSideX4, DynamicsX4, F64x4, Lane, V3};
use crate::plant::{Dynamics, Terms};
use crate::threshold::ModelBound;

/// Four episodes' model bounds and nominal dynamics (per-episode constants, lane `i`
/// is episode `i`).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct BoundX4 {
    model: DynamicsX4,
    bound: ModelBound<F64x4>,
}

impl BoundX4 {
    /// Gather four episodes' bounds and nominal models.
    pub(crate) fn gather(b: [&ModelBound; 4], model: [&Dynamics; 4]) -> Self {
        Self { model: DynamicsX4::gather(model), bound: ModelBound::gather(b) }
    }
}

/// One sub-env's model-side quantities at its measured state (what
/// [`measured_lanes`] gives per lane).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Measured {
    /// Nominal terms at the measured state.
    pub terms: Terms,
    /// Torque-error bound `W` at the measured state and the held torque.
    pub w: Vector3<f64>,
    /// Nominal acceleration there.
    pub a: Vector3<f64>,
    /// Acceleration-error bound `η̄` from `w`.
    pub eta: Vector3<f64>,
    /// Coupling bound `|E|` at the terms.
    pub coupling: [[f64; 3]; 3],
}

/// Four vectors from three joint lanes.
#[inline(always)]
fn scatter3<L: Lane>(v: &V3<L>) -> [Vector3<f64>; 4] {
    let (x, y, z) = (v[0].store(), v[1].store(), v[2].store());
    [
        Vector3::new(x[0], y[0], z[0]),
        Vector3::new(x[1], y[1], z[1]),
        Vector3::new(x[2], y[2], z[2]),
        Vector3::new(x[3], y[3], z[3]),
    ]
}

/// [`ModelBound::torque_bound`] and [`ModelBound::eta_from_torque`] of four sub-envs at
/// the terms they hold, their held torques and measured velocities: `(W, a_n, η̄)` per
/// lane, in lanes `L`.
#[inline(always)]
pub(crate) fn start_bounds_lanes<L: Lane>(
    b: &BoundX4,
    terms: [&Terms; 4],
    tau: [&Vector3<f64>; 4],
    qd: [&Vector3<f64>; 4],
    side: &mut BankSideX4,
) -> [[Vector3<f64>; 3]; 4] {
    let t = Terms::<L>::gather_lanes(terms);
    let (tau, qd) = (gather3::<L>(tau), gather3::<L>(qd));
    let bound = b.bound.load::<L>();
    let (w, a) = bound.torque_bound3(&t, &tau, &qd);
    (side.w0, side.a0) = (store3(&w), store3(&a));
    let eta = bound.eta_from_torque3(bound.inv_det_floor(t.s2), t.c2, &w);
    side.eta0 = store3(&eta);
    let (w, a, eta) = (scatter3(&w), scatter3(&a), scatter3(&eta));
    [[w[0], a[0], eta[0]], [w[1], a[1], eta[1]], [w[2], a[2], eta[2]], [w[3], a[3], eta[3]]]
}

/// [`Dynamics::terms`] of the nominal models at four measured states, then at those
/// terms [`ModelBound::torque_bound`] (with the held torques),
/// [`ModelBound::eta_from_torque`] and [`ModelBound::coupling_bound`]: the terms into
/// `out` (in place: no copy of the four results), everything into `side`'s lanes
/// ([`BankSideX4::measured_rest`] gives a lane's bounds as a [`Measured`]).
#[inline(always)]
pub(crate) fn measured_lanes<L: Lane>(
    b: &BoundX4,
    q: [&Vector3<f64>; 4],
    qd: [&Vector3<f64>; 4],
    tau: [&Vector3<f64>; 4],
    out: &mut [Measured; 4],
    side: &mut BankSideX4,
) {
    let (q, qd, tau) = (gather3::<L>(q), gather3::<L>(qd), gather3::<L>(tau));
    let t = b.model.load::<L>().terms3(&q, &qd);
    let bound = b.bound.load::<L>();
    let (w, a) = bound.torque_bound3(&t, &tau, &qd);
    let inv_det = bound.inv_det_floor(t.s2);
    let eta = bound.eta_from_torque3(inv_det, t.c2, &w);
    let e = bound.coupling_bound3(inv_det, &t);
    (side.w1, side.a1) = (store3(&w), store3(&a));
    side.e = [st(e[0]), st(e[1]), st(e[2]), st(e[3]), st(e[4])];
    side.m = [st(t.m11), st(t.m12), st(t.m22), st(t.m33)];
    (side.k, side.s2, side.c2) = (st(t.k), st(t.s2), st(t.c2));
    side.eta1 = store3(&eta);
    side.bias = [st(t.v[0] + t.g[0]), st(t.v[1] + t.g[1]), st(t.v[2] + t.g[2])];
    (side.inv_det, side.inv_m33) = (st(t.inv_det), st(t.inv_m33));
    (side.tau, side.qd) = (store3(&tau), store3(&qd));
    let terms = t.scatter();
    for (m, t) in out.iter_mut().zip(terms) {
        m.terms = t;
    }
}

impl BankSideX4 {
    /// Lane `i`'s bounds at the measured state (what [`measured_lanes`] leaves in the
    /// lanes) into `m`: `w`, `a`, `eta` and `coupling`, for the scalar code that reads
    /// them (a started bank, the scalar detection).
    #[inline]
    pub(crate) fn measured_rest(&self, i: usize, m: &mut Measured) {
        let v = |x: &[F64x4; 3]| Vector3::new(x[0].0[i], x[1].0[i], x[2].0[i]);
        let e = |k: usize| self.e[k].0[i];
        (m.w, m.a, m.eta) = (v(&self.w1), v(&self.a1), v(&self.eta1));
        m.coupling = [[e(0), e(1), 0.0], [e(2), e(3), 0.0], [0.0, 0.0, e(4)]];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lanes::{dispatch, LaneFn};
    use crate::math::Real;
    use crate::scenario::UncertaintyBounds;
    use rand::{RngExt, SeedableRng};

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    fn terms_bits(t: &Terms) -> Vec<u64> {
        let mut v = vec![t.m11, t.m12, t.m22, t.m33, t.s2, t.c2, t.k, t.inv_det, t.inv_m33];
        v.extend(t.v.iter().chain(t.g.iter()));
        bits(&v)
    }

    /// [`start_bounds_lanes`] and [`measured_lanes`] in lanes `L`, with the measured
    /// lanes' bounds read back.
    #[derive(Clone, Copy)]
    struct Both<'a> {
        b: &'a BoundX4,
        held: [&'a Terms; 4],
        q: [&'a Vector3<f64>; 4],
        qd: [&'a Vector3<f64>; 4],
        tau: [&'a Vector3<f64>; 4],
    }

    impl LaneFn for Both<'_> {
        type Out = ([[Vector3<f64>; 3]; 4], [Measured; 4]);
        #[inline(always)]
        fn call<L: Lane>(self) -> Self::Out {
            let mut side = BankSideX4::default();
            let start = start_bounds_lanes::<L>(self.b, self.held, self.tau, self.qd, &mut side);
            let mut meas = [Measured::default(); 4];
            measured_lanes::<L>(self.b, self.q, self.qd, self.tau, &mut meas, &mut side);
            for (i, m) in meas.iter_mut().enumerate() {
                side.measured_rest(i, m);
            }
            (start, meas)
        }
    }

    /// Every lane of [`start_bounds_lanes`] and [`measured_lanes`] (plain arrays and,
    /// where the CPU has it, AVX2) is the scalar code bit for bit, over random arms,
    /// uncertainty boxes and states, zeros included.
    #[test]
    fn lane_bounds_are_the_scalar_bounds_bit_for_bit() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut u = |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
        for round in 0..4000 {
            let arms = [0; 4].map(|_| crate::lanes::random_arm(&mut u));
            let boxes = [0; 4].map(|_| UncertaintyBounds {
                mass_rel: u(0.0, 0.3),
                payload: [0.0, u(0.0, 0.1)],
                length_rel: if round % 5 == 0 { 0.0 } else { u(0.0, 0.05) },
                viscous: Vector3::new(u(0.0, 0.5), u(0.0, 0.5), u(0.0, 2.0)),
                coulomb: Vector3::new(u(0.0, 0.3), u(0.0, 0.3), u(0.0, 1.0)),
                disturbance: Vector3::new(u(0.0, 0.5), u(0.0, 0.5), u(0.0, 1.0)),
                ..UncertaintyBounds::default()
            });
            let bounds = [0, 1, 2, 3].map(|i| ModelBound::new(&arms[i], &boxes[i]));
            let dynamics = arms.map(|a| a.dynamics());
            let zero = round % 7 == 0;
            let q = [0; 4].map(|_| Vector3::new(u(-4.0, 4.0), if zero { 0.0 } else { u(-4.0, 4.0) }, u(0.0, 0.6)));
            let qd = [0; 4].map(|_| Vector3::new(if zero { 0.0 } else { u(-5.0, 5.0) }, u(-5.0, 5.0), u(-1.0, 1.0)));
            let tau = [0; 4].map(|_| {
                if round % 11 == 0 {
                    Vector3::zeros()
                } else {
                    Vector3::new(u(-40.0, 40.0), u(-40.0, 40.0), u(-60.0, 60.0))
                }
            });
            let held = [0, 1, 2, 3].map(|i| dynamics[i].terms(&q[(i + 1) % 4], &qd[(i + 2) % 4]));
            let lanes = BoundX4::gather(bounds.each_ref(), dynamics.each_ref());
            let both =
                Both { b: &lanes, held: held.each_ref(), q: q.each_ref(), qd: qd.each_ref(), tau: tau.each_ref() };
            let ((start, meas), (start_plain, meas_plain)) = (dispatch(both), both.call::<F64x4>());
            for i in 0..4 {
                let bd = &bounds[i];
                let (w0, a0) = bd.torque_bound(&held[i], &tau[i], &qd[i]);
                let eta0 = bd.eta_from_torque(&w0, &held[i]);
                let want = [bits(w0.as_slice()), bits(a0.as_slice()), bits(eta0.as_slice())];
                for got in [&start[i], &start_plain[i]] {
                    let got = [bits(got[0].as_slice()), bits(got[1].as_slice()), bits(got[2].as_slice())];
                    assert_eq!(got, want, "round {round}, lane {i}: start bounds");
                }
                let t1 = dynamics[i].terms(&q[i], &qd[i]);
                let (w1, a1) = bd.torque_bound(&t1, &tau[i], &qd[i]);
                let eta1 = bd.eta_from_torque(&w1, &t1);
                let e = bd.coupling_bound(&t1);
                for m in [&meas[i], &meas_plain[i]] {
                    assert_eq!(terms_bits(&m.terms), terms_bits(&t1), "round {round}, lane {i}: terms");
                    assert_eq!(bits(m.w.as_slice()), bits(w1.as_slice()), "round {round}, lane {i}: W");
                    assert_eq!(bits(m.a.as_slice()), bits(a1.as_slice()), "round {round}, lane {i}: a");
                    assert_eq!(bits(m.eta.as_slice()), bits(eta1.as_slice()), "round {round}, lane {i}: eta");
                    assert_eq!(bits(&m.coupling.concat()), bits(&e.concat()), "round {round}, lane {i}: coupling");
                }
            }
        }
    }

    /// The lane `max` / `min` are `math::max` / `math::min` bit for bit, NaNs and zeros
    /// included; and those are `f64::max` / `f64::min` but where the first operand is NaN
    /// or both are zeros (of `+0` and `-0` Rust lets either come out). The kernel's bounds
    /// never let the zero choice through: every `max` / `min` there feeds a sum that
    /// starts at `+0` or adds a positive constant (the bit-identity test above draws zero
    /// states and torques); a NaN first operand means a state that has already diverged.
    #[test]
    fn lane_max_min_are_math_max_min() {
        let vals = std::hint::black_box([0.0, -0.0, 1.0, -1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 2.5e-310]);
        for &a in &vals {
            for &b in &vals {
                let (x, y) = (F64x4([a, b, a, b]), F64x4([b, a, b, a]));
                let check = |mx: [f64; 4], mn: [f64; 4], what: &str| {
                    for i in 0..4 {
                        let (p, q) = std::hint::black_box((x.0[i], y.0[i]));
                        assert_eq!(mx[i].to_bits(), crate::math::max(p, q).to_bits(), "{what} max({p}, {q})");
                        assert_eq!(mn[i].to_bits(), crate::math::min(p, q).to_bits(), "{what} min({p}, {q})");
                        if p.is_nan() || (p == 0.0 && q == 0.0) {
                            continue;
                        }
                        assert_eq!(mx[i].to_bits(), p.max(q).to_bits(), "{what} f64::max({p}, {q})");
                        assert_eq!(mn[i].to_bits(), p.min(q).to_bits(), "{what} f64::min({p}, {q})");
                    }
                };
                check(x.max(y).0, x.min(y).0, "plain");
                #[cfg(target_arch = "x86_64")]
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2.
                    let (mx, mn) = unsafe { max_min_avx2(x.0, y.0) };
                    check(mx, mn, "AVX2");
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn max_min_avx2(x: [f64; 4], y: [f64; 4]) -> ([f64; 4], [f64; 4]) {
        use crate::lanes::avx2::Avx;
        let (a, b) = (Avx::load(x), Avx::load(y));
        (a.max(b).store(), a.min(b).store())
    }
}
