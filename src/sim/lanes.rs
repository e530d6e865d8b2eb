//! The lanes driver: [`Sim::step_period4`] steps four simulations' control periods
//! together, each stage's kernel on four lanes where all four run it ([`crate::lanes`]),
//! the scalar step of each where they part (a sub-env that ended, adapts, sub-steps its
//! plant); every sim keeps the bits of [`Sim::step_period`].

use std::cell::Cell;

use nalgebra::Vector3;
use rand::Rng;

use super::stage::{Laps, NoLaps, Stage};
use super::{Command, PeriodReport, PlantStep, Sim};
use crate::lanes::{
    bank_filters_lanes, BankSideX4, BankStep, DetectStep, DetectX4, FiltersX4, Lane, LaneFn, Measured, Peaks,
};
use crate::plant::State;

impl Sim {
    /// [`Sim::step_period`] of four simulations with the same `frame_skip` at once:
    /// whenever all four run, their bounds at the start of a physics step, their plants
    /// (component-fault forces from the scalar code, per lane and stage), their model
    /// side at the measured state, their bank filters and (while no observer adapts)
    /// their detection are stepped together in SIMD lanes ([`crate::lanes`]);
    /// each simulation's bits are those of [`Sim::step_period`] (the same operations on
    /// its own state, in the same order).
    pub(crate) fn step_period4<R: Rng + ?Sized>(
        sims: [&mut Sim; 4],
        cmds: [&Command; 4],
        rngs: [&mut R; 4],
    ) -> [PeriodReport; 4] {
        Self::step_period4_laps(sims, cmds, rngs, &mut NoLaps)
    }

    /// [`Sim::step_period4`], marking the end of each stage of the four sims' physics
    /// step ([`Stage`]) in `laps` (the per-period gathers into lanes
    /// count in the first step's control, the write-back of the bank filters at the
    /// period's end in its last report). The lane type is chosen once per period
    /// ([`crate::lanes::dispatch`]: AVX2 where the CPU has it).
    #[inline]
    pub(crate) fn step_period4_laps<R: Rng + ?Sized, P: Laps>(
        sims: [&mut Sim; 4],
        cmds: [&Command; 4],
        rngs: [&mut R; 4],
        laps: &mut P,
    ) -> [PeriodReport; 4] {
        crate::lanes::dispatch(Period { sims, cmds, rngs, laps })
    }
}

/// The arguments of one [`Sim::step_period4_laps`], run in the lane type
/// [`crate::lanes::dispatch`] picks.
struct Period<'a, 'b, R: ?Sized, P> {
    sims: [&'a mut Sim; 4],
    cmds: [&'a Command; 4],
    rngs: [&'a mut R; 4],
    laps: &'b mut P,
}

impl<R: Rng + ?Sized, P: Laps> LaneFn for Period<'_, '_, R, P> {
    type Out = [PeriodReport; 4];
    #[inline(always)]
    fn call<V: Lane>(self) -> [PeriodReport; 4] {
        period::<V, R, P>(self.sims, self.cmds, self.rngs, self.laps)
    }
}

/// The body of [`Sim::step_period4_laps`] in lanes `V`.
#[inline(always)]
fn period<V: Lane, R: Rng + ?Sized, P: Laps>(
    mut sims: [&mut Sim; 4],
    cmds: [&Command; 4],
    rngs: [&mut R; 4],
    laps: &mut P,
) -> [PeriodReport; 4] {
    {
        let mut reps = [PeriodReport::default(); 4];
        let mut done = [0usize; 4];
        let mut active = [true; 4];
        let frame_skip = sims[0].cfg.frame_skip;
        let dt = sims[0].cfg.dt;
        debug_assert!(sims.iter().all(|s| s.cfg.frame_skip == frame_skip && s.cfg.dt == dt));
        // The per-episode constants in lanes once per period (no reset inside a period).
        let mut plant = crate::lanes::PlantX4::gather(
            [0, 1, 2, 3].map(|i| &sims[i].plant_dyn),
            [0, 1, 2, 3].map(|i| &sims[i].scenario.uncertainty),
        );
        let bounds = crate::lanes::BoundX4::gather(
            [0, 1, 2, 3].map(|i| sims[i].threshold.bound()),
            [0, 1, 2, 3].map(|i| &sims[i].model_dyn),
        );
        let bank = crate::lanes::BankX4::gather(dt, [0, 1, 2, 3].map(|i| &sims[i].filter_consts));
        // The four banks' filter states in lanes while every step runs in lanes (written
        // back to the banks before a scalar step and at the end of the period).
        let mut held: Option<FiltersX4> = None;
        // The four detection states and the period's peaks in lanes while every step's
        // detection runs in lanes (written back likewise, and as soon as an observer
        // adapts or a position sensor is distrusted: scalar code reads them then).
        let mut det: Option<DetectX4> = None;
        // The model side of the current step in lanes, for the bank filters.
        let mut side = BankSideX4::default();
        let mut measured = [Measured::default(); 4];
        // Every field a step reads is written in it first (the control part, then the
        // bounds): held over the period rather than zeroed per step.
        let mut steps = [PlantStep::default(); 4];
        for _ in 0..frame_skip {
            let mut pending: [Option<&mut PlantStep>; 4] = [None, None, None, None];
            for (i, (slot, p)) in pending.iter_mut().zip(steps.iter_mut()).enumerate() {
                if active[i] && sims[i].physics_begin_control(cmds[i], p) {
                    *slot = Some(p);
                }
            }
            laps.lap(Stage::Control);
            let mut next = [State::default(); 4];
            if let [Some(p0), Some(p1), Some(p2), Some(p3)] = &mut pending {
                let view = [&*sims[0], &*sims[1], &*sims[2], &*sims[3]];
                let start = crate::lanes::start_bounds_lanes::<V>(
                    &bounds,
                    view.map(|s| &s.terms),
                    [&p0.tau, &p1.tau, &p2.tau, &p3.tau],
                    view.map(|s| &s.qd_m),
                    &mut side,
                );
                for (p, [w, a, eta]) in [p0, p1, p2, p3].into_iter().zip(start) {
                    (p.w0, p.a0, p.eta0) = (w, a, eta);
                }
                laps.lap(Stage::StartBounds);
                plant.set_step(
                    [0, 1, 2, 3].map(|i| pending[i].as_ref().map_or(Vector3::zeros(), |p| p.drive)),
                    view.map(Sim::component_forces_possible),
                );
                let acted = [(); 4].map(|_| Cell::new(0u8));
                let forces = |i: usize, s: f64, q: &Vector3<f64>, qd: &Vector3<f64>| {
                    view[i].scenario.faults.component_force_noting(view[i].t + s, q, qd, &acted[i])
                };
                next = crate::lanes::rk4_plant_lanes::<V>(&plant, &view.map(|s| s.state), dt, &forces);
                for (i, (p, a)) in pending.iter_mut().zip(&acted).enumerate() {
                    if let Some(p) = p {
                        p.acted = a.get();
                        // A plant that needs sub-steps this step: its own, scalar (the
                        // lane's single step is dropped).
                        if view[i].plant_substeps() > 1 {
                            (next[i], p.acted) = view[i].plant_step(p);
                        }
                    }
                }
            } else {
                for i in 0..4 {
                    if let Some(p) = &mut pending[i] {
                        sims[i].start_bounds(p);
                        (next[i], p.acted) = sims[i].plant_step(p);
                    }
                }
            }
            laps.lap(Stage::Plant);
            let mut qd_prev: [Option<Vector3<f64>>; 4] = [None; 4];
            for i in 0..4 {
                if let (true, Some(p)) = (active[i], &pending[i]) {
                    qd_prev[i] = sims[i].physics_end_measure(p, next[i], &mut *rngs[i]);
                }
            }
            laps.lap(Stage::Sensors);
            // All four measured (so all four pending): their model sides in lanes, the
            // observers and alarms one by one, the bank filters of the four in lanes
            // (skipped by a sub-env that diverged in its observer), the rest one by one.
            let lanes = qd_prev.iter().all(Option::is_some);
            // Whether this step's residual peaks are taken in lanes (its detection ran
            // there and the bank filters are held).
            let mut lane_peaks = false;
            if lanes {
                let tau = [0, 1, 2, 3].map(|i| pending[i].as_ref().map_or(Vector3::zeros(), |p| p.tau));
                {
                    let view = [&*sims[0], &*sims[1], &*sims[2], &*sims[3]];
                    let (q, qd) = (view.map(|s| &s.q_m), view.map(|s| &s.qd_m));
                    crate::lanes::measured_lanes::<V>(&bounds, q, qd, tau.each_ref(), &mut measured, &mut side);
                }
                laps.lap(Stage::ModelSide);
                let mut kin: [Option<[bool; 3]>; 4] = [None; 4];
                let crossed = if sims.iter().all(|s| s.detects_in_lanes()) {
                    let d = det.get_or_insert_with(|| {
                        let view = [&*sims[0], &*sims[1], &*sims[2], &*sims[3]];
                        DetectX4::gather(
                            dt,
                            view.map(Sim::detect_state),
                            view.map(Sim::detect_consts),
                            reps.each_ref().map(PeriodReport::peaks),
                        )
                    });
                    let zero = Vector3::zeros();
                    let g0 = [0, 1, 2, 3].map(|i| pending[i].as_ref().map_or(&zero, |p| &p.g0));
                    let v0 = [0, 1, 2, 3].map(|i| qd_prev[i].as_ref().unwrap_or(&zero));
                    let q_raw = [&sims[0].q_raw, &sims[1].q_raw, &sims[2].q_raw, &sims[3].q_raw];
                    d.step::<V>(DetectStep { side: &side, g0, qd_prev: v0, q_raw })
                } else {
                    None
                };
                if let Some(c) = crossed {
                    for i in 0..4 {
                        let c = c.env(i);
                        sims[i].terms = measured[i].terms;
                        sims[i].raise_alarms(&c);
                        kin[i] = Some(c.kinematic);
                    }
                } else {
                    // Some observer adapts, trusts no sensor or diverged: the scalar
                    // detection, from and to the sims' own state.
                    if let Some(d) = det.take() {
                        put_back(&d, &mut sims, &mut reps);
                    }
                    for i in 0..4 {
                        side.measured_rest(i, &mut measured[i]);
                        if let (Some(p), Some(v)) = (&pending[i], &qd_prev[i]) {
                            kin[i] = sims[i].observe_detect(p, &measured[i], v);
                        }
                    }
                }
                laps.lap(Stage::Detection);
                let commit = kin.map(|k| k.is_some());
                let [s0, s1, s2, s3] = &mut sims;
                let st = BankStep {
                    side: &side,
                    tau: tau.each_ref(),
                    tau0: [&s0.tau0, &s1.tau0, &s2.tau0, &s3.tau0],
                    q: [&s0.q_m, &s1.q_m, &s2.q_m, &s3.q_m],
                    qd: [&s0.qd_m, &s1.qd_m, &s2.qd_m, &s3.qd_m],
                };
                if commit == [true; 4] {
                    let held = held.get_or_insert_with(|| {
                        FiltersX4::gather([&s0.bank.filters, &s1.bank.filters, &s2.bank.filters, &s3.bank.filters])
                    });
                    held.step::<V>(&bank, st);
                    let all = s0.bank.active() || s1.bank.active() || s2.bank.active() || s3.bank.active();
                    let f = [&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters];
                    held.publish(f, all);
                } else {
                    // Rare (a sub-env diverged in its observer): from and to the banks.
                    if let Some(h) = held.take() {
                        h.scatter([
                            &mut s0.bank.filters,
                            &mut s1.bank.filters,
                            &mut s2.bank.filters,
                            &mut s3.bank.filters,
                        ]);
                    }
                    let f = [&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters];
                    bank_filters_lanes::<V>(&bank, f, st, commit);
                }
                for i in 0..4 {
                    if let (Some(p), Some(k)) = (&pending[i], kin[i]) {
                        if crossed.is_some() && sims[i].bank.active() {
                            // A started bank's tests read the bounds (the scalar
                            // detection has taken them already).
                            side.measured_rest(i, &mut measured[i]);
                        }
                        sims[i].observe_isolate(cmds[i], p, &measured[i], k, false);
                    }
                }
                lane_peaks = crossed.is_some();
            } else {
                // The scalar bank filters read and write the banks' own state. (A
                // profile charges this rare branch's model side and detection to the
                // isolation stage: one mark after it.)
                if let Some(d) = det.take() {
                    put_back(&d, &mut sims, &mut reps);
                }
                if let Some(h) = held.take() {
                    let [s0, s1, s2, s3] = &mut sims;
                    h.scatter([&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters]);
                }
                for i in 0..4 {
                    if let (Some(p), Some(v)) = (&pending[i], &qd_prev[i]) {
                        measured[i] = sims[i].measured(&p.tau);
                        sims[i].physics_end_observe(cmds[i], p, &measured[i], v);
                    }
                }
            }
            laps.lap(Stage::Isolation);
            for i in 0..4 {
                if !active[i] {
                    continue;
                }
                if sims[i].termination.is_some() {
                    reps[i].termination = sims[i].termination;
                    active[i] = false;
                    continue;
                }
                done[i] += 1;
                laps.steps(1);
                if lane_peaks {
                    sims[i].accumulate_track(&mut reps[i]);
                } else {
                    sims[i].accumulate(&mut reps[i]);
                }
            }
            if let (true, Some(d), Some(h)) = (lane_peaks, &mut det, &held) {
                d.peaks::<V>(h);
            }
            if let Some(d) = det.take_if(|_| !sims.iter().all(|s| s.detects_in_lanes())) {
                // An observer started adapting: the next step's control and sensors
                // read its state.
                put_back(&d, &mut sims, &mut reps);
            }
            laps.lap(Stage::Report);
            if !active.iter().any(|&a| a) {
                break;
            }
        }
        if let Some(h) = held.take() {
            let [s0, s1, s2, s3] = &mut sims;
            h.scatter([&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters]);
        }
        if let Some(d) = det.take() {
            put_back(&d, &mut sims, &mut reps);
        }
        for i in 0..4 {
            sims[i].finish_period(&mut reps[i], done[i]);
        }
        reps
    }
}

/// Write the detection states and peaks `d` held in lanes back to four sims and their
/// period reports.
#[inline]
fn put_back(d: &DetectX4, sims: &mut [&mut Sim; 4], reps: &mut [PeriodReport; 4]) {
    let (states, peaks) = d.scatter();
    for ((s, st), (r, p)) in sims.iter_mut().zip(states).zip(reps.iter_mut().zip(peaks)) {
        s.set_detect_state(&st);
        r.set_peaks(&p);
    }
}

impl PeriodReport {
    /// The period's residual peaks so far, as [`DetectX4`] holds them.
    #[inline]
    fn peaks(&self) -> Peaks {
        Peaks {
            residual: self.peak_residual.into(),
            ratio: self.peak_ratio.into(),
            kinematic: self.peak_kinematic_ratio.into(),
            torque: self.peak_torque_ratio.into(),
        }
    }

    /// Take back the peaks [`DetectX4`] held.
    #[inline]
    fn set_peaks(&mut self, p: &Peaks) {
        self.peak_residual = p.residual.into();
        self.peak_ratio = p.ratio.into();
        self.peak_kinematic_ratio = p.kinematic.into();
        self.peak_torque_ratio = p.torque.into();
    }
}
