//! The detection thresholds keep their promise (no false alarm while the true plant is
//! inside the assumed uncertainty box), tested against that premise; the kinematic
//! residual sees sensor faults; the isolation bank names the right class; the
//! accommodation estimates match the diagnosis.

use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use scara_fault::faults::{smooth_sign, FaultClass};
use scara_fault::scenario::UncertaintyBounds;
use scara_fault::threshold::{plant_box, ModelBound};
use scara_fault::{ArmParams, Command, EnvRng, Fault, FaultKind, FaultSet, SamplerConfig, Scenario, Sim, SimConfig};

fn configs() -> Vec<(&'static str, SamplerConfig)> {
    let mut base = SamplerConfig::randomized();
    base.noise_q = 0.0;
    base.noise_qd = 0.0;
    let mut small = base;
    small.mass_mismatch = 0.01;
    small.length_mismatch = 0.0;
    small.payload = (0.0, 0.0);
    small.viscous = 0.0;
    small.coulomb = 0.0;
    small.disturbance = 0.0;
    let mut hard = base;
    hard.mass_mismatch = 0.1;
    hard.length_mismatch = 0.05;
    hard.disturbance = 0.5;
    let mut no_pad = base;
    no_pad.viscous = 0.0;
    no_pad.coulomb = 0.0;
    no_pad.disturbance = 0.0;
    let mut large = base;
    large.mass_mismatch = 0.3;
    large.length_mismatch = 0.1;
    large.payload = (0.0, 0.2);
    vec![
        ("randomized", base),
        ("small mass box", small),
        ("hard", hard),
        ("no friction/disturbance", no_pad),
        ("large box", large),
    ]
}

/// A point of the parameter box: corner `bits` (one bit per parameter) or, with
/// `bits = None`, uniform inside.
fn plant_at(lo: &ArmParams, hi: &ArmParams, bits: Option<u32>, rng: &mut EnvRng) -> ArmParams {
    let pick = |i: u32, a: f64, b: f64, rng: &mut EnvRng| match bits {
        Some(m) => {
            if m & (1 << i) != 0 {
                b
            } else {
                a
            }
        }
        None => {
            if b > a {
                rng.random_range(a..b)
            } else {
                a
            }
        }
    };
    let mut p = *lo;
    p.m1 = pick(0, lo.m1, hi.m1, rng);
    p.m2 = pick(1, lo.m2, hi.m2, rng);
    p.m3 = pick(2, lo.m3, hi.m3, rng);
    p.l1 = pick(3, lo.l1, hi.l1, rng);
    p.l2 = pick(4, lo.l2, hi.l2, rng);
    p
}

#[test]
fn the_bound_holds_at_every_box_corner_and_random_state() {
    let mut rng = EnvRng::seed_from_u64(3);
    let nominal = ArmParams::default();
    let mut samples = 0usize;
    let mut tightest = [0.0f64; 3];
    for (name, cfg) in configs() {
        let b: UncertaintyBounds = cfg.bounds();
        let bound = ModelBound::new(&nominal, &b);
        let (lo, hi) = plant_box(&nominal, &b);
        for k in 0..40_000u32 {
            let plant = plant_at(&lo, &hi, if k % 2 == 0 { Some((k / 2) % 32) } else { None }, &mut rng);
            let q = Vector3::new(
                rng.random_range(-3.2..3.2),
                if k % 7 == 0 { rng.random_range(-0.05..0.05) } else { rng.random_range(-3.2..3.2) },
                rng.random_range(0.0..0.6),
            );
            let qd =
                Vector3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-1.0..1.0));
            let tau = Vector3::new(
                rng.random_range(-60.0..60.0),
                rng.random_range(-40.0..40.0),
                rng.random_range(-40.0..40.0),
            );
            let mut unm = Vector3::zeros();
            for j in 0..3 {
                let cv = if cfg.viscous > 0.0 { rng.random_range(0.0..cfg.viscous) } else { 0.0 };
                let cc = if cfg.coulomb > 0.0 { rng.random_range(0.0..cfg.coulomb) } else { 0.0 };
                let d = if cfg.disturbance > 0.0 { rng.random_range(-cfg.disturbance..cfg.disturbance) } else { 0.0 };
                unm[j] = cv * qd[j] + cc * smooth_sign(qd[j]) + d;
            }
            let tn = nominal.terms(&q, &qd);
            let a_n = nominal.forward_dynamics(&q, &qd, &tau);
            let a_t = plant.forward_dynamics(&q, &qd, &(tau - unm));
            let eta = a_n - a_t;
            let eta_bar = bound.eta_bar(&tn, &tau, &qd);
            let (w_bar, _) = bound.torque_bound(&tn, &tau, &qd);
            let mt: Matrix3<f64> = plant.mass_matrix(&q);
            let w = mt * eta;
            let e_true = tn.mass_matrix() * mt.try_inverse().unwrap() - Matrix3::identity();
            let e_bar = bound.coupling_bound(&tn);
            for j in 0..3 {
                assert!(
                    eta[j].abs() <= eta_bar[j] * (1.0 + 1e-9) + 1e-12,
                    "{name}: |eta_{j}| {} > {}",
                    eta[j],
                    eta_bar[j]
                );
                assert!(w[j].abs() <= w_bar[j] * (1.0 + 1e-9) + 1e-12, "{name}: |w_{j}| {} > {}", w[j], w_bar[j]);
                for l in 0..3 {
                    assert!(
                        e_true[(j, l)].abs() <= e_bar[j][l] + 1e-12,
                        "{name}: |E_{j}{l}| {} > {}",
                        e_true[(j, l)],
                        e_bar[j][l]
                    );
                }
                if eta_bar[j] > 0.0 {
                    tightest[j] = tightest[j].max(eta[j].abs() / eta_bar[j]);
                }
            }
            samples += 1;
        }
    }
    assert_eq!(samples, 200_000);
    // The bound is not vacuous: some samples come close to it.
    assert!(tightest.iter().all(|&r| r > 0.3), "largest |eta| / eta_bar per joint: {tightest:?}");
}

fn healthy_alarm_count(cfg: &SamplerConfig, episodes: usize, seed: u64) -> usize {
    let mut rng = EnvRng::seed_from_u64(seed);
    let mut alarms = 0;
    for _ in 0..episodes {
        let sc = cfg.sample(&mut rng, Some(true));
        let mut s = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
        for _ in 0..5000 {
            s.physics_step(&Command::default(), &mut rng);
        }
        if s.alarm().time.is_some() {
            alarms += 1;
        }
    }
    alarms
}

#[test]
fn healthy_noise_free_plants_inside_the_box_never_raise_an_alarm() {
    // 5 uncertainty configurations x 200 episodes of 5 s, default settings.
    for (i, (name, cfg)) in configs().into_iter().enumerate() {
        let n = healthy_alarm_count(&cfg, 200, 1000 + i as u64);
        assert_eq!(n, 0, "{name}: {n} of 200 healthy noise-free episodes raised an alarm");
    }
}

#[test]
fn measurement_noise_false_alarms_stay_near_the_design_rate() {
    // Exact model, measurement noise only: every alarm is the noise term's. The design
    // rate per test is erfc(6 / sqrt 2) = 2.0e-9; over the 45 000 tests of an episode
    // (three residual families on three joints) the union bound is 9e-5.
    let mut cfg = SamplerConfig::paper();
    cfg.noise_q = 1e-4;
    cfg.noise_qd = 1e-3;
    cfg.random_reference = true;
    let n = healthy_alarm_count(&cfg, 300, 77);
    assert!(n <= 1, "{n} of 300 noisy healthy episodes raised an alarm");
}

#[test]
fn noisy_randomized_healthy_episodes_stay_quiet_including_the_start() {
    // The initial estimates start at the first noisy measurement; the thresholds carry
    // that start-up error (their `rho` terms). Without it, 9 of 20383 healthy episodes
    // of the mass-mismatch study alarmed within 53 ms of the start.
    let n = healthy_alarm_count(&SamplerConfig::randomized(), 2000, 4242);
    assert!(n <= 1, "{n} of 2000 noisy healthy randomized episodes raised an alarm");
}

fn run(faults: &[Fault], randomized: bool, seed: u64, engage: bool) -> Sim {
    let mut rng = EnvRng::seed_from_u64(seed);
    let mut sc = if randomized {
        SamplerConfig::randomized().sample(&mut rng, Some(true))
    } else {
        Scenario::exact(FaultSet::healthy())
    };
    sc.faults = FaultSet::new(faults).unwrap();
    let mut s = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
    for _ in 0..5000 {
        let cmd = Command { engage: engage && s.alarm().time.is_some(), ..Default::default() };
        s.physics_step(&cmd, &mut rng);
    }
    s
}

#[test]
fn position_sensor_faults_cross_the_kinematic_residual_and_are_isolated_as_sensor_faults() {
    for (kind, mag) in [(FaultKind::SensorBias, 0.01), (FaultKind::SensorDrift, 0.02), (FaultKind::SensorStuck, 1.0)] {
        for joint in 0..3 {
            for seed in 0..3 {
                let f = Fault::abrupt(kind, joint, mag, 1.5);
                let s = run(&[f], true, seed, true);
                let t = s.alarm_kinematic().time.unwrap_or_else(|| panic!("{kind:?} on {joint}: no kinematic alarm"));
                assert!((1.5..2.0).contains(&t), "{kind:?} on {joint}: kinematic alarm at {t}");
                let d = s.decision();
                assert_eq!((d.joint, d.category), (Some(joint), Some(FaultClass::Sensor)), "{kind:?} on {joint}");
            }
        }
    }
}

#[test]
fn the_kinematic_residual_stays_quiet_under_dynamic_faults() {
    for kind in [FaultKind::Viscous, FaultKind::Coulomb, FaultKind::ActuatorGain, FaultKind::ActuatorLock] {
        for joint in 0..3 {
            let (lo, hi) = kind.default_magnitude();
            let s = run(&[Fault::abrupt(kind, joint, hi.max(lo), 1.0)], false, 1, true);
            assert!(s.alarm_kinematic().time.is_none(), "{kind:?} on {joint}: kinematic alarm");
            assert!(s.alarm().time.is_some(), "{kind:?} on {joint}: not detected");
        }
    }
}

#[test]
fn the_bank_isolates_the_paper_faults_and_h_estimates_only_actuator_faults() {
    for (kind, mag) in [(FaultKind::Viscous, 4.0), (FaultKind::Coulomb, 2.0), (FaultKind::ActuatorGain, 0.5)] {
        for joint in 0..3 {
            let s = run(&[Fault::abrupt(kind, joint, mag, 1.0)], false, 5, true);
            let d = s.decision();
            assert_eq!(d.joint, Some(joint), "{kind:?} on {joint}: isolated joint");
            let t = d.joint_time.unwrap() - 1.0;
            assert!((0.0..0.05).contains(&t), "{kind:?} on {joint}: joint isolated after {t} s");
            if let Some(c) = d.category {
                assert_eq!(c, kind.class(), "{kind:?} on {joint}: wrong category");
            }
            let h = s.observer().h[joint];
            if kind == FaultKind::ActuatorGain {
                assert!((h - mag).abs() < 0.05, "{kind:?} on {joint}: H = {h}");
            } else {
                assert!(h.abs() < 0.05, "{kind:?} on {joint}: H = {h} absorbs a component fault");
            }
        }
    }
}

#[test]
fn the_bank_never_names_a_wrong_joint_on_single_dynamic_faults_under_uncertainty() {
    let mut named = 0;
    for kind in [FaultKind::Viscous, FaultKind::Coulomb, FaultKind::ActuatorGain, FaultKind::ActuatorBias] {
        for joint in 0..3 {
            for seed in 0..3 {
                let (_, hi) = kind.default_magnitude();
                let s = run(&[Fault::abrupt(kind, joint, hi, 1.5)], true, 10 + seed, true);
                if let Some(j) = s.decision().joint {
                    assert_eq!(j, joint, "{kind:?} on {joint} (seed {seed}) isolated as joint {j}");
                    named += 1;
                }
            }
        }
    }
    // Measured: 20 of 36 (the rest undecided: the fault torque does not clear the bound on
    // the other rows by enough to exclude their hypotheses).
    assert!(named >= 18, "only {named} of 36 episodes isolated a joint");
}

#[test]
fn the_category_comparison_names_actuator_and_component_faults_and_keeps_velocity_noise_a_sensor_fault() {
    // The exact plant, abrupt faults at the upper end of their sampled range, the
    // category as the bank has it at the end of the episode.
    let category = |kind: FaultKind, mag: f64, joint: usize| {
        let d = *run(&[Fault::abrupt(kind, joint, mag, 1.0)], false, 5, true).decision();
        assert!(d.joint.is_none_or(|j| j == joint), "{kind:?} on {joint}: joint {:?}", d.joint);
        d.joint.and(d.category)
    };
    for joint in 0..3 {
        for (kind, mag) in [(FaultKind::Viscous, 6.0), (FaultKind::Coulomb, 4.0), (FaultKind::ActuatorGain, 0.6)] {
            assert_eq!(category(kind, mag, joint), Some(kind.class()), "{kind:?} on {joint}");
        }
        // A noisy velocity reading leaves neither torque fit clearly better: it stays
        // a velocity-sensor fault.
        assert_eq!(category(FaultKind::SensorNoise, 0.1, joint), Some(FaultClass::Sensor), "noise on {joint}");
    }
    for joint in 0..2 {
        for (kind, mag) in [(FaultKind::Misbalance, 4.0), (FaultKind::ActuatorBias, 4.0)] {
            assert_eq!(category(kind, mag, joint), Some(kind.class()), "{kind:?} on {joint}");
        }
    }
    // On the prismatic joint a misbalance and a bias are the same constant force: no
    // comparison can tell them apart, and the bank says so.
    for kind in [FaultKind::Misbalance, FaultKind::ActuatorBias] {
        assert_eq!(category(kind, 4.0, 2), None, "{kind:?} on the prismatic joint");
    }
}
