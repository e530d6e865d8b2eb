//! Physics properties of the plant: SPD mass matrix, energy conservation, power balance.

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use scara_fault::plant::rk4_step;
use scara_fault::{ArmParams, EnvRng, State};

fn random_q(rng: &mut EnvRng) -> Vector3<f64> {
    Vector3::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0), rng.random_range(0.0..0.6))
}

#[test]
fn mass_matrix_is_symmetric_positive_definite() {
    let mut rng = EnvRng::seed_from_u64(7);
    for arm in [ArmParams::default(), ArmParams { l1: 0.3, l2: 2.0, m1: 0.1, m2: 5.0, m3: 0.01, ..Default::default() }]
    {
        for _ in 0..10_000 {
            let m = arm.mass_matrix(&random_q(&mut rng));
            assert_eq!(m, m.transpose());
            let eig = m.symmetric_eigenvalues();
            assert!(eig.min() > 0.0, "M not positive definite: {eig}");
            assert!(m.cholesky().is_some());
        }
    }
}

#[test]
fn mass_matrix_matches_design_formulas() {
    let a = ArmParams::default();
    let q: Vector3<f64> = Vector3::new(0.3, 0.7, 0.2);
    let c2 = q[1].cos();
    let m22 = a.l2 * a.l2 * (a.m2 / 3.0 + a.m3);
    let m11 = a.l1 * a.l1 * (a.m1 / 3.0 + a.m2 + a.m3) + a.l1 * a.l2 * (a.m2 + 2.0 * a.m3) * c2 + m22;
    let m12 = m22 + a.l1 * a.l2 * (a.m2 / 2.0 + a.m3) * c2;
    let expected = Matrix3::new(m11, m12, 0.0, m12, m22, 0.0, 0.0, 0.0, a.m3);
    assert!((a.mass_matrix(&q) - expected).abs().max() < 1e-14);
    let h = a.l1 * a.l2 * (a.m2 / 2.0 + a.m3) * q[1].sin();
    let qd = Vector3::new(0.4, -1.1, 0.3);
    let v = a.coriolis(&q, &qd);
    assert!((v[0] + h * (2.0 * qd[0] * qd[1] + qd[1] * qd[1])).abs() < 1e-14);
    assert!((v[1] - h * qd[0] * qd[0]).abs() < 1e-14);
    assert_eq!(v[2], 0.0);
    assert_eq!(a.gravity(), Vector3::new(0.0, 0.0, -a.m3 * a.g));
}

#[test]
fn forward_dynamics_inverts_the_equation_of_motion() {
    let a = ArmParams::default();
    let mut rng = EnvRng::seed_from_u64(3);
    for _ in 0..1000 {
        let q = random_q(&mut rng);
        let qd = Vector3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-1.0..1.0));
        let tau =
            Vector3::new(rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0), rng.random_range(-20.0..20.0));
        let qdd = a.forward_dynamics(&q, &qd, &tau);
        let lhs = a.mass_matrix(&q) * qdd + a.coriolis(&q, &qd) + a.gravity();
        assert!((lhs - tau).abs().max() < 1e-10);
    }
}

fn free_energy_drift(arm: ArmParams, s0: State, seconds: f64) -> f64 {
    let dt = 1e-3;
    let e0 = arm.energy(&s0.q, &s0.qd);
    let ke0 = 0.5 * s0.qd.dot(&(arm.mass_matrix(&s0.q) * s0.qd));
    let scale = ke0 + (arm.m3 * arm.g * s0.q[2]).abs();
    let mut s = s0;
    let mut worst: f64 = 0.0;
    for _ in 0..(seconds / dt).round() as usize {
        s = rk4_step(&s, dt, |_, q, qd| arm.forward_dynamics(q, qd, &Vector3::zeros()));
        worst = worst.max((arm.energy(&s.q, &s.qd) - e0).abs() / scale);
    }
    worst
}

#[test]
fn energy_is_conserved_in_free_motion() {
    let s0 = State { q: Vector3::new(0.1, 0.5, 0.3), qd: Vector3::new(1.5, -2.0, 0.2) };
    let drift = free_energy_drift(ArmParams::default(), s0, 10.0);
    assert!(drift < 1e-6, "relative energy drift {drift:e} over 10 s");
    let no_g = ArmParams { g: 0.0, ..Default::default() };
    let drift = free_energy_drift(no_g, s0, 10.0);
    assert!(drift < 1e-6, "relative energy drift {drift:e} over 10 s (g = 0)");
}

#[test]
fn power_balance_de_dt_equals_qd_dot_tau() {
    let a = ArmParams::default();
    let mut rng = EnvRng::seed_from_u64(11);
    for _ in 0..500 {
        let q = random_q(&mut rng);
        let qd = Vector3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-1.0..1.0));
        let tau =
            Vector3::new(rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0), rng.random_range(-10.0..10.0));
        let qdd = a.forward_dynamics(&q, &qd, &tau);
        // dE/dt by central differences along the trajectory.
        let h = 1e-6;
        let e_plus = a.energy(&(q + qd * h), &(qd + qdd * h));
        let e_minus = a.energy(&(q - qd * h), &(qd - qdd * h));
        let de = (e_plus - e_minus) / (2.0 * h);
        let p = qd.dot(&tau);
        assert!((de - p).abs() < 1e-5 * (1.0 + p.abs()), "dE/dt = {de}, q'·tau = {p}");
    }
}

#[test]
fn integrated_work_matches_energy_change() {
    let a = ArmParams::default();
    let dt = 1e-3;
    let mut s = State { q: Vector3::new(0.0, 0.4, 0.3), qd: Vector3::zeros() };
    let e0 = a.energy(&s.q, &s.qd);
    let mut work = 0.0;
    for k in 0..2000 {
        let t = k as f64 * dt;
        let tau = Vector3::new(2.0 * (3.0 * t).sin(), -1.5 * (2.0 * t).cos(), -4.0 + (5.0 * t).sin());
        // Torque held over the step (zero-order hold); work by Simpson over the RK4 stages.
        let mut p = [0.0; 3];
        let next = rk4_step(&s, dt, |_, q, qd| a.forward_dynamics(q, qd, &tau));
        let mid = rk4_step(&s, dt / 2.0, |_, q, qd| a.forward_dynamics(q, qd, &tau));
        p[0] = s.qd.dot(&tau);
        p[1] = mid.qd.dot(&tau);
        p[2] = next.qd.dot(&tau);
        work += dt / 6.0 * (p[0] + 4.0 * p[1] + p[2]);
        s = next;
    }
    let de = a.energy(&s.q, &s.qd) - e0;
    assert!((de - work).abs() < 1e-6 * (1.0 + work.abs()), "ΔE = {de}, work = {work}");
}

#[test]
fn min_inertia_bounds_the_mass_matrix_from_below() {
    let mut rng = EnvRng::seed_from_u64(11);
    for _ in 0..200 {
        let arm = ArmParams {
            m1: rng.random_range(0.1..5.0),
            m2: rng.random_range(0.1..5.0),
            m3: rng.random_range(0.05..3.0),
            l1: rng.random_range(0.2..1.0),
            l2: rng.random_range(0.2..1.0),
            ..ArmParams::default()
        };
        let [revolute, prismatic] = arm.dynamics().min_inertia();
        assert!(revolute > 0.0 && prismatic == arm.m3);
        for k in 0..=64 {
            let q = Vector3::new(0.0, -std::f64::consts::PI + k as f64 * std::f64::consts::PI / 32.0, 0.1);
            let m = arm.mass_matrix(&q);
            let block = m.fixed_view::<2, 2>(0, 0).into_owned().symmetric_eigenvalues();
            assert!(block.min() >= revolute * (1.0 - 1e-12), "lambda_min {} < bound {revolute}", block.min());
        }
    }
}

/// The plant's position and velocity agree under stiff friction: over every 0.1 s after
/// the onset of a strong Coulomb or Stribeck fault (or from the start, with the plant's
/// own unmodelled Coulomb friction that strong), the true position's change equals the
/// integral of the true velocity. A single RK4 step over `dt` (no sub-steps) breaks this
/// on the lighter links: the smoothed sign's slope makes the velocity chatter about zero
/// while the position creeps (seen as q2 rising at +1.0 mrad/s while q2' averaged -2.6).
#[test]
fn stiff_friction_keeps_position_and_velocity_consistent() {
    use scara_fault::{Command, Fault, FaultKind, FaultSet, SamplerConfig, Sim, SimConfig};
    let cfg = SimConfig::default();
    let dt = cfg.dt;
    let mut worst: f64 = 0.0;
    // `None`: no fault, the plant's own (unmodelled) Coulomb friction that strong, from
    // the start (the sub-step count before any onset).
    let cases = [(Some(FaultKind::Coulomb), 3.67), (Some(FaultKind::Coulomb), 10.0), (Some(FaultKind::Stribeck), 3.0)];
    for (kind, magnitude) in cases.into_iter().chain([(None, 3.67)]) {
        for joint in 0..3 {
            for seed in 0..3u64 {
                let mut rng = EnvRng::seed_from_u64(seed);
                let mut scenario = SamplerConfig::randomized().sample(&mut rng, Some(false));
                let onset = if kind.is_some() { 0.2 } else { 0.0 };
                match kind {
                    Some(kind) => {
                        scenario.faults = FaultSet::new(&[Fault::abrupt(kind, joint, magnitude, onset)]).unwrap()
                    }
                    None => {
                        scenario.faults = FaultSet::healthy();
                        scenario.uncertainty.coulomb[joint] = magnitude;
                    }
                }
                let mut sim = Sim::new(cfg, scenario, &mut rng).unwrap();
                let mut states = Vec::new();
                for _ in 0..2000 {
                    sim.physics_step(&Command::default(), &mut rng);
                    states.push(*sim.state());
                }
                let start = ((onset + 0.01) / dt) as usize;
                for w in (start..states.len() - 100).step_by(100) {
                    let integral: Vector3<f64> =
                        (w..w + 100).map(|k| 0.5 * dt * (states[k].qd + states[k + 1].qd)).sum();
                    let dq = states[w + 100].q - states[w].q;
                    let gap = (dq - integral).abs().max();
                    worst = worst.max(gap);
                    assert!(
                        gap < 2e-6,
                        "{} {magnitude} on joint {joint}, seed {seed}, t {:.2} s: dq {dq:?} against the \
                         integrated velocity {integral:?}",
                        kind.map_or("unmodelled coulomb", |k| k.name()),
                        w as f64 * dt
                    );
                }
            }
        }
    }
    println!("largest gap between dq and the integrated velocity over 0.1 s: {worst:.2e}");
}
