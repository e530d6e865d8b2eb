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
    bank_filters_lanes, measured_lanes, rk4_plant_lanes, start_bounds_lanes, BankSideX4, BankStep, BankX4, BoundX4,
    DetectStep, DetectX4, FiltersX4, Lane, LaneFn, Measured, Peaks, PlantX4,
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

/// What four sims' control period holds in lanes from one physics step to the next:
/// the per-episode constants (gathered once per period: no reset inside a period), the
/// filter and detection states while every step runs them in lanes (written back to
/// the sims before any scalar code reads them and at the period's end), the model side
/// of the current step, and each sim's [`PlantStep`].
struct Held {
    plant: PlantX4,
    bounds: BoundX4,
    bank: BankX4,
    filters: Option<FiltersX4>,
    det: Option<DetectX4>,
    side: BankSideX4,
    measured: [Measured; 4],
    /// Every field a step reads is written in it first (the control part, then the
    /// bounds): held over the period rather than zeroed per step.
    steps: [PlantStep; 4],
}

/// The body of [`Sim::step_period4_laps`] in lanes `V`: per physics step the stages
/// of [`Sim::physics_step`] in its order, each on four lanes where all four sims run
/// it, one by one where they part.
#[inline(always)]
fn period<V: Lane, R: Rng + ?Sized, P: Laps>(
    mut sims: [&mut Sim; 4],
    cmds: [&Command; 4],
    rngs: [&mut R; 4],
    laps: &mut P,
) -> [PeriodReport; 4] {
    let mut reps = [PeriodReport::default(); 4];
    let (mut done, mut active) = ([0usize; 4], [true; 4]);
    let (frame_skip, dt) = (sims[0].cfg.frame_skip, sims[0].cfg.dt);
    debug_assert!(sims.iter().all(|s| s.cfg.frame_skip == frame_skip && s.cfg.dt == dt));
    let mut x = Held {
        plant: PlantX4::gather(sims.each_ref().map(|s| &s.plant_dyn), sims.each_ref().map(|s| &s.scenario.uncertainty)),
        bounds: BoundX4::gather(sims.each_ref().map(|s| s.threshold.bound()), sims.each_ref().map(|s| &s.model_dyn)),
        bank: BankX4::gather(dt, sims.each_ref().map(|s| &s.filter_consts)),
        filters: None,
        det: None,
        side: BankSideX4::default(),
        measured: [Measured::default(); 4],
        steps: [PlantStep::default(); 4],
    };
    for _ in 0..frame_skip {
        let mut pending = [false; 4];
        for i in 0..4 {
            pending[i] = active[i] && sims[i].physics_begin_control(cmds[i], &mut x.steps[i]);
        }
        laps.lap(Stage::Control);
        let next = x.plant::<V, P>(&sims, pending, dt, laps);
        laps.lap(Stage::Plant);
        let mut qd_prev: [Option<Vector3<f64>>; 4] = [None; 4];
        for i in 0..4 {
            if pending[i] {
                qd_prev[i] = sims[i].physics_end_measure(&x.steps[i], next[i], &mut *rngs[i]);
            }
        }
        laps.lap(Stage::Sensors);
        // All four measured (so all four pending): in lanes; else one by one.
        let lane_peaks = if let [Some(v0), Some(v1), Some(v2), Some(v3)] = &qd_prev {
            x.observe::<V, P>(&mut sims, cmds, [v0, v1, v2, v3], &mut reps, laps)
        } else {
            x.observe_scalar(&mut sims, cmds, pending, &qd_prev, &mut reps);
            false
        };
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
        if let (true, Some(d), Some(h)) = (lane_peaks, &mut x.det, &x.filters) {
            d.peaks::<V>(h);
        }
        if let Some(d) = x.det.take_if(|_| !sims.iter().all(|s| s.detects_in_lanes())) {
            // An observer started adapting: the next step's control and sensors
            // read its state.
            put_back(&d, &mut sims, &mut reps);
        }
        laps.lap(Stage::Report);
        if !active.iter().any(|&a| a) {
            break;
        }
    }
    x.write_back(&mut sims, &mut reps);
    for i in 0..4 {
        sims[i].finish_period(&mut reps[i], done[i]);
    }
    reps
}

impl Held {
    /// The bounds at the start of the step and the true plants over it for the
    /// `pending` sims: in lanes if all four are (a sub-env whose plant needs sub-steps
    /// this step then takes its own scalar step: the lane's single step is dropped).
    #[inline(always)]
    fn plant<V: Lane, P: Laps>(
        &mut self,
        sims: &[&mut Sim; 4],
        pending: [bool; 4],
        dt: f64,
        laps: &mut P,
    ) -> [State; 4] {
        let view = sims.each_ref().map(|s| &**s);
        let mut next = [State::default(); 4];
        if pending != [true; 4] {
            for i in (0..4).filter(|&i| pending[i]) {
                view[i].start_bounds(&mut self.steps[i]);
                (next[i], self.steps[i].acted) = view[i].plant_step(&self.steps[i]);
            }
            return next;
        }
        let p = &mut self.steps;
        let tau = [&p[0].tau, &p[1].tau, &p[2].tau, &p[3].tau];
        let qd = view.map(|s| &s.qd_m);
        let start = start_bounds_lanes::<V>(&self.bounds, view.map(|s| &s.terms), tau, qd, &mut self.side);
        for (p, [w, a, eta]) in p.iter_mut().zip(start) {
            (p.w0, p.a0, p.eta0) = (w, a, eta);
        }
        laps.lap(Stage::StartBounds);
        self.plant.set_step(p.each_ref().map(|p| p.drive), view.map(Sim::component_forces_possible));
        let acted = [(); 4].map(|_| Cell::new(0u8));
        let forces = |i: usize, s: f64, q: &Vector3<f64>, qd: &Vector3<f64>| {
            view[i].scenario.faults.component_force_noting(view[i].t + s, q, qd, &acted[i])
        };
        next = rk4_plant_lanes::<V>(&self.plant, &view.map(|s| s.state), dt, &forces);
        for i in 0..4 {
            p[i].acted = acted[i].get();
            if view[i].plant_substeps() > 1 {
                (next[i], p[i].acted) = view[i].plant_step(&p[i]);
            }
        }
        next
    }

    /// The rest of a physics step of four measured sims: their model sides in lanes,
    /// the detection in lanes while no observer adapts (else one by one, from and to
    /// the sims' own state), the bank filters in lanes (skipped by a sub-env that
    /// diverged in its observer), the bank's tests one by one. Whether the step's
    /// residual peaks are taken in lanes.
    #[inline(always)]
    fn observe<V: Lane, P: Laps>(
        &mut self,
        sims: &mut [&mut Sim; 4],
        cmds: [&Command; 4],
        qd_prev: [&Vector3<f64>; 4],
        reps: &mut [PeriodReport; 4],
        laps: &mut P,
    ) -> bool {
        let p = &self.steps;
        let tau = [&p[0].tau, &p[1].tau, &p[2].tau, &p[3].tau];
        {
            let view = sims.each_ref().map(|s| &**s);
            let (q, qd) = (view.map(|s| &s.q_m), view.map(|s| &s.qd_m));
            measured_lanes::<V>(&self.bounds, q, qd, tau, &mut self.measured, &mut self.side);
        }
        laps.lap(Stage::ModelSide);
        let mut kin: [Option<[bool; 3]>; 4] = [None; 4];
        let crossed = if sims.iter().all(|s| s.detects_in_lanes()) {
            let d = self.det.get_or_insert_with(|| {
                let view = sims.each_ref().map(|s| &**s);
                DetectX4::gather(
                    view[0].cfg.dt,
                    view.map(Sim::detect_state),
                    view.map(Sim::detect_consts),
                    reps.each_ref().map(PeriodReport::peaks),
                )
            });
            let g0 = [&p[0].g0, &p[1].g0, &p[2].g0, &p[3].g0];
            let q_raw = [&sims[0].q_raw, &sims[1].q_raw, &sims[2].q_raw, &sims[3].q_raw];
            d.step::<V>(DetectStep { side: &self.side, g0, qd_prev, q_raw })
        } else {
            None
        };
        if let Some(c) = crossed {
            for i in 0..4 {
                let c = c.env(i);
                sims[i].terms = self.measured[i].terms;
                sims[i].raise_alarms(&c);
                kin[i] = Some(c.kinematic);
            }
        } else {
            // Some observer adapts, trusts no sensor or diverged: the scalar detection.
            if let Some(d) = self.det.take() {
                put_back(&d, sims, reps);
            }
            for i in 0..4 {
                self.side.measured_rest(i, &mut self.measured[i]);
                kin[i] = sims[i].observe_detect(&p[i], &self.measured[i], qd_prev[i]);
            }
        }
        laps.lap(Stage::Detection);
        let commit = kin.map(|k| k.is_some());
        let [s0, s1, s2, s3] = sims;
        let st = BankStep {
            side: &self.side,
            tau,
            tau0: [&s0.tau0, &s1.tau0, &s2.tau0, &s3.tau0],
            q: [&s0.q_m, &s1.q_m, &s2.q_m, &s3.q_m],
            qd: [&s0.qd_m, &s1.qd_m, &s2.qd_m, &s3.qd_m],
        };
        if commit == [true; 4] {
            let held = self.filters.get_or_insert_with(|| {
                FiltersX4::gather([&s0.bank.filters, &s1.bank.filters, &s2.bank.filters, &s3.bank.filters])
            });
            held.step::<V>(&self.bank, st);
            let all = s0.bank.active() || s1.bank.active() || s2.bank.active() || s3.bank.active();
            held.publish([&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters], all);
        } else {
            // Rare (a sub-env diverged in its observer): from and to the banks.
            if let Some(h) = self.filters.take() {
                h.scatter([&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters]);
            }
            let f = [&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters];
            bank_filters_lanes::<V>(&self.bank, f, st, commit);
        }
        for i in 0..4 {
            if let Some(k) = kin[i] {
                if crossed.is_some() && sims[i].bank.active() {
                    // A started bank's tests read the bounds (the scalar detection has
                    // taken them already).
                    self.side.measured_rest(i, &mut self.measured[i]);
                }
                sims[i].observe_isolate(cmds[i], &p[i], &self.measured[i], k, false);
            }
        }
        crossed.is_some()
    }

    /// The rest of a physics step one sim at a time, from and to the sims' own state
    /// (a sim ended or was not measured this step). A profile charges this rare
    /// branch's model side and detection to the isolation stage.
    #[inline(always)]
    fn observe_scalar(
        &mut self,
        sims: &mut [&mut Sim; 4],
        cmds: [&Command; 4],
        pending: [bool; 4],
        qd_prev: &[Option<Vector3<f64>>; 4],
        reps: &mut [PeriodReport; 4],
    ) {
        self.write_back(sims, reps);
        for i in 0..4 {
            if let (true, Some(v)) = (pending[i], &qd_prev[i]) {
                self.measured[i] = sims[i].measured(&self.steps[i].tau);
                sims[i].physics_end_observe(cmds[i], &self.steps[i], &self.measured[i], v);
            }
        }
    }

    /// Write the states held in lanes back to the sims and their reports.
    #[inline(always)]
    fn write_back(&mut self, sims: &mut [&mut Sim; 4], reps: &mut [PeriodReport; 4]) {
        if let Some(d) = self.det.take() {
            put_back(&d, sims, reps);
        }
        if let Some(h) = self.filters.take() {
            let [s0, s1, s2, s3] = sims;
            h.scatter([&mut s0.bank.filters, &mut s1.bank.filters, &mut s2.bank.filters, &mut s3.bank.filters]);
        }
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
