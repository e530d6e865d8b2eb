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

use super::{gather3, ld, load3, sin_cos, sup, F64x4, Lane};
use crate::isolation::{FilterConsts, FilterInput, Filters};

/// Four episodes' constants of the bank's filters (lane `i` is episode `i`).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct BankX4 {
    /// The physics step (the same in every lane).
    dt: f64,
    c: FilterConsts<F64x4>,
}

impl BankX4 {
    /// Gather four episodes' constants, formed at their physics step `dt`.
    pub(crate) fn gather(dt: f64, c: [&FilterConsts; 4]) -> Self {
        Self { dt, c: FilterConsts::gather(c) }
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
pub(crate) struct FiltersX4(Filters<F64x4>);

impl FiltersX4 {
    /// The four banks' filter states.
    pub(crate) fn gather(f: [&Filters; 4]) -> Self {
        Self(Filters::gather(f))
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
        let v = |a: &[F64x4; 3], i: usize| [a[0].0[i], a[1].0[i], a[2].0[i]];
        for (i, b) in f.into_iter().enumerate() {
            b.zeta = v(&x.zeta, i);
            b.bound = v(&x.bound, i);
            if all {
                b.rough = v(&x.rough, i);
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
    /// their bank), in lanes `L`.
    #[inline(always)]
    pub(crate) fn step<L: Lane>(&mut self, c: &BankX4, s: BankStep<'_>) {
        filters_step::<L>(c, &mut self.0, s)
    }
}

/// One physics step of four sub-envs' bank filters from and to their `Filters`, in
/// lanes `L`; lane `i`'s new state is written to `f[i]` only where `commit[i]` (a
/// sub-env that diverged in this step's observer skips its bank, as in the scalar step).
#[inline(always)]
pub(crate) fn bank_filters_lanes<L: Lane>(c: &BankX4, f: [&mut Filters; 4], s: BankStep<'_>, commit: [bool; 4]) {
    let [f0, f1, f2, f3] = f;
    let mut x = Filters::gather([&*f0, &*f1, &*f2, &*f3]);
    filters_step::<L>(c, &mut x, s);
    scatter(&x, [f0, f1, f2, f3], commit);
}

/// Lane `i` of the state written to `f[i]` where `commit[i]`.
#[inline(always)]
fn scatter(s: &Filters<F64x4>, f: [&mut Filters; 4], commit: [bool; 4]) {
    let one = s.scatter();
    for ((x, new), keep) in f.into_iter().zip(one).zip(commit) {
        if keep {
            *x = new;
        }
    }
}

/// [`Filters::step3`] on four lanes, on the state in memory, with the model side's
/// lanes as they are.
#[inline(always)]
fn filters_step<L: Lane>(c: &BankX4, x: &mut Filters<F64x4>, s: BankStep<'_>) {
    let side = s.side;
    let w0 = load3::<L>(&side.w0);
    let w1 = load3::<L>(&side.w1);
    let e = &side.e;
    let input = FilterInput {
        m: [ld::<L>(&side.m[0]), ld::<L>(&side.m[1]), ld::<L>(&side.m[2]), ld::<L>(&side.m[3])],
        k: ld::<L>(&side.k),
        s2: ld::<L>(&side.s2),
        c2: ld::<L>(&side.c2),
        a0: load3::<L>(&side.a0),
        a1: load3::<L>(&side.a1),
        // W = W0 sup W1 (nalgebra's `sup`, as the scalar caller forms it).
        w: [sup(w0[0], w1[0]), sup(w0[1], w1[1]), sup(w0[2], w1[2])],
        e: [ld::<L>(&e[0]), ld::<L>(&e[1]), ld::<L>(&e[2]), ld::<L>(&e[3]), ld::<L>(&e[4])],
        tau: gather3::<L>(s.tau),
        tau0: gather3::<L>(s.tau0),
        cos_q1: sin_cos(L::load([s.q[0].x, s.q[1].x, s.q[2].x, s.q[3].x])).1,
        qd: gather3::<L>(s.qd),
    };
    x.step3::<L>(c.dt, &c.c, &input);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::isolation::{noise_gain, BankConsts, BankInput, IsolationBank};
    use crate::lanes::{dispatch, measured_lanes, start_bounds_lanes, BoundX4, LaneFn, Measured};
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
        /// One step of the held filters and of the filters from and to the banks, in
        /// lanes `L`.
        struct Both<'a> {
            c: &'a BankX4,
            st: BankStep<'a>,
            held: &'a mut FiltersX4,
            full: [&'a mut Filters; 4],
            commit: [bool; 4],
        }
        impl LaneFn for Both<'_> {
            type Out = ();
            #[inline(always)]
            fn call<L: Lane>(self) {
                self.held.step::<L>(self.c, self.st);
                bank_filters_lanes::<L>(self.c, self.full, self.st, self.commit);
            }
        }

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
            let f = consts.map(|x| FilterConsts::new(&x));
            let c = BankX4::gather(dt, f.each_ref());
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
                let start = start_bounds_lanes::<F64x4>(
                    &lanes,
                    held_terms.each_ref(),
                    tau.each_ref(),
                    qd.each_ref(),
                    &mut side,
                );
                let mut meas = [Measured::default(); 4];
                measured_lanes::<F64x4>(&lanes, q.each_ref(), qd.each_ref(), tau.each_ref(), &mut meas, &mut side);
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
                let mut plain_state = Filters::gather(plain.each_ref());
                filters_step::<F64x4>(&c, &mut plain_state, st);
                let [p0, p1, p2, p3] = &mut plain;
                scatter(&plain_state, [p0, p1, p2, p3], [true; 4]);
                // From and to the banks, lane `step % 4` not committed (then caught up).
                let skip = step % 4;
                let commit = [0, 1, 2, 3].map(|i| i != skip);
                let before = full[skip];
                let [f0, f1, f2, f3] = &mut full;
                dispatch(Both { c: &c, st, held: &mut held, full: [f0, f1, f2, f3], commit });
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
