//! Observer, thresholds and the analytic FTC in the kernel, without Python.

use rand::SeedableRng;
use scara_fault::{
    Command, Env, EnvConfig, EnvRng, Fault, FaultKind, FaultSet, Profile, Role, SamplerConfig, Scenario, Sim, SimConfig,
};

fn sim(faults: &[Fault]) -> (Sim, EnvRng) {
    let mut rng = EnvRng::seed_from_u64(5);
    let s = Sim::new(SimConfig::default(), Scenario::exact(FaultSet::new(faults).unwrap()), &mut rng).unwrap();
    (s, rng)
}

#[test]
fn healthy_exact_model_has_tiny_residuals_and_no_alarm() {
    let cfg = SamplerConfig::paper();
    let mut rng = EnvRng::seed_from_u64(1);
    // The default reference and random references (sinusoids and point-to-point).
    let mut scenarios = vec![Scenario::exact(FaultSet::healthy())];
    let random = SamplerConfig { random_reference: true, ..cfg };
    for _ in 0..6 {
        scenarios.push(random.sample(&mut rng, Some(true)));
    }
    for sc in scenarios {
        let mut s = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
        let mut worst: f64 = 0.0;
        for _ in 0..10_000 {
            s.physics_step(&Command::default(), &mut rng);
            worst = worst.max(s.residual().amax());
        }
        assert!(worst < 1e-3, "healthy residual reached {worst}");
        assert!(s.alarm_adaptive().time.is_none() && s.alarm_fixed().time.is_none());
    }
}

#[test]
fn h_converges_to_an_actuator_fault() {
    for (joint, alpha) in [(2usize, 0.4), (0, 0.3), (1, -0.3)] {
        let (mut s, mut rng) = sim(&[Fault::abrupt(FaultKind::ActuatorGain, joint, alpha, 0.5)]);
        for _ in 0..20_000 {
            let engage = s.alarm_adaptive().time.is_some();
            s.physics_step(&Command { engage, ..Default::default() }, &mut rng);
        }
        let h = s.observer().h[joint];
        assert!((h - alpha).abs() < 0.1 * alpha.abs(), "joint {joint}: H = {h}, fault alpha = {alpha}");
    }
}

#[test]
fn h_converges_exactly_when_only_h_adapts() {
    // With the RBF networks frozen, the actuator fault is the only explanation of the
    // residual, and H converges to it to within 1 %.
    for (joint, alpha) in [(2usize, 0.4), (0, 0.3), (1, -0.3)] {
        let mut cfg = SimConfig::default();
        cfg.observer.gain_l = 0.0;
        cfg.observer.gain_s = 0.0;
        let mut rng = EnvRng::seed_from_u64(5);
        let f = FaultSet::new(&[Fault::abrupt(FaultKind::ActuatorGain, joint, alpha, 0.5)]).unwrap();
        let mut s = Sim::new(cfg, Scenario::exact(f), &mut rng).unwrap();
        for _ in 0..20_000 {
            let engage = s.alarm_adaptive().time.is_some();
            s.physics_step(&Command { engage, ..Default::default() }, &mut rng);
        }
        let h = s.observer().h[joint];
        assert!((h - alpha).abs() < 0.01 * alpha.abs(), "joint {joint}: H = {h}, fault alpha = {alpha}");
    }
}

fn rmse_after(faults: &[Fault], engage: bool, onset: f64) -> ([f64; 3], Option<f64>) {
    let (mut s, mut rng) = sim(faults);
    let mut sq = [0.0; 3];
    let mut n = 0.0;
    for _ in 0..5000 {
        let cmd = Command { engage: engage && s.alarm_adaptive().time.is_some(), ..Default::default() };
        s.physics_step(&cmd, &mut rng);
        if s.time() >= onset {
            let (qr, _, _) = s.reference_now();
            let e = s.state().q - qr;
            for j in 0..3 {
                sq[j] += e[j] * e[j];
            }
            n += 1.0;
        }
    }
    (sq.map(|x| (x / n).sqrt()), s.engaged().1)
}

#[test]
fn analytic_ftc_detects_paper_faults_fast_and_cuts_rmse() {
    for kind in [FaultKind::Viscous, FaultKind::Coulomb, FaultKind::ActuatorGain] {
        for joint in 0..3 {
            let mag = match kind {
                FaultKind::Viscous => 4.0,
                FaultKind::Coulomb => 2.0,
                _ => 0.5,
            };
            let f = [Fault::abrupt(kind, joint, mag, 1.0)];
            let (with, engaged) = rmse_after(&f, true, 1.0);
            let (without, _) = rmse_after(&f, false, 1.0);
            let delay = engaged.expect("engaged") - 1.0;
            assert!((0.0..0.05).contains(&delay), "{kind:?} on joint {joint}: delay {delay}");
            let ratio = without[joint] / with[joint];
            assert!(ratio > 5.0, "{kind:?} on joint {joint}: RMSE ratio {ratio} ({with:?} vs {without:?})");
        }
    }
}

#[test]
fn every_fault_kind_and_profile_runs_finite() {
    for &kind in FaultKind::ALL {
        for profile in [
            Profile::Abrupt,
            Profile::Incipient { kappa: 2.0 },
            Profile::Intermittent { period: 0.3, duty: 0.5 },
            Profile::Region { var: scara_fault::faults::RegionVar::Speed, lo: 0.1, hi: 10.0 },
        ] {
            let (lo, hi) = kind.default_magnitude();
            let f = Fault { kind, joint: 1, magnitude: 0.5 * (lo + hi), onset: 0.3, profile };
            let (mut s, mut rng) = sim(&[f]);
            for _ in 0..2000 {
                let engage = s.alarm_adaptive().time.is_some();
                s.physics_step(&Command { engage, ..Default::default() }, &mut rng);
            }
            // A stuck position/velocity sensor blinds the loop: the arm runs away and
            // the episode ends as diverged. Every other kind keeps the loop stable.
            if kind != FaultKind::SensorStuck {
                assert!(s.termination().is_none(), "{kind:?} {profile:?} diverged");
            }
            assert!(s.state().is_finite() && s.residual().iter().all(|x| x.is_finite()));
        }
    }
}

#[test]
fn state_roundtrip_continues_bit_identically() {
    let cfg = EnvConfig::default();
    let mut a = Env::new(cfg).unwrap();
    a.reset(Some(9), None, Some(false)).unwrap();
    for i in 0..150 {
        a.step(scara_fault::Action::Engage(i > 100)).unwrap();
    }
    let mut b = Env::from_bytes(&a.to_bytes().unwrap()).unwrap();
    let mut c = a.clone();
    let mut oa = [0.0; scara_fault::Role::Supervisor.obs_dim()];
    let mut ob = [0.0; scara_fault::Role::Supervisor.obs_dim()];
    let mut oc = [0.0; scara_fault::Role::Supervisor.obs_dim()];
    for i in 0..200 {
        let act = scara_fault::Action::Engage(i > 20);
        let ra = a.step(act).unwrap();
        let rb = b.step(act).unwrap();
        c.step(act).unwrap();
        a.write_obs(&mut oa);
        b.write_obs(&mut ob);
        c.write_obs(&mut oc);
        assert_eq!(oa.map(f64::to_bits), ob.map(f64::to_bits));
        assert_eq!(oa.map(f64::to_bits), oc.map(f64::to_bits));
        assert_eq!(ra.reward.total().to_bits(), rb.reward.total().to_bits());
    }
}

#[test]
fn same_seed_same_rollout_different_seed_different() {
    let roll = |seed: u64| {
        let mut e = Env::new(EnvConfig { role: Role::Controller, ..Default::default() }).unwrap();
        e.reset(Some(seed), None, None).unwrap();
        let mut out = Vec::new();
        let mut o = [0.0; scara_fault::Role::Controller.obs_dim()];
        for _ in 0..300 {
            e.step(scara_fault::Action::Correction(nalgebra::Vector3::new(0.01, -0.02, 0.0))).unwrap();
            e.write_obs(&mut o);
            out.extend(o.iter().map(|x| x.to_bits()));
        }
        out
    };
    assert_eq!(roll(4), roll(4));
    assert_ne!(roll(4), roll(5));
}

#[test]
fn invalid_parameters_are_typed_errors() {
    let mut cfg = EnvConfig::default();
    cfg.sim.dt = -1.0;
    let e = Env::new(cfg).unwrap_err();
    assert!(e.to_string().contains("dt"), "{e}");
    let mut cfg = EnvConfig::default();
    cfg.sampler.nominal.m2 = 0.0;
    assert!(Env::new(cfg).unwrap_err().to_string().contains("m2"));
    let mut cfg = EnvConfig::default();
    cfg.sim.control.kp[1] = -3.0;
    assert!(Env::new(cfg).unwrap_err().to_string().contains("kp[1]"));
    assert!(FaultKind::from_name("gremlins").unwrap_err().to_string().contains("viscous"));
    let bad = Fault::abrupt(FaultKind::ActuatorGain, 0, 1.5, 0.0);
    assert!(FaultSet::new(&[bad]).unwrap_err().to_string().contains("magnitude"));
    let bad = Fault::abrupt(FaultKind::Viscous, 3, 1.0, 0.0);
    assert!(FaultSet::new(&[bad]).unwrap_err().to_string().contains("joint"));
    assert!(Env::from_bytes(&[1, 2, 3]).is_err());
}

#[test]
fn a_diverging_simulation_terminates_with_finite_state() {
    let mut cfg = SimConfig { dt: 0.01, ..Default::default() };
    cfg.control.kp = nalgebra::Vector3::repeat(1e5);
    cfg.control.kd = nalgebra::Vector3::repeat(1e4);
    cfg.control.tau_max = nalgebra::Vector3::repeat(1e9);
    let mut rng = EnvRng::seed_from_u64(0);
    let mut sc = Scenario::exact(FaultSet::healthy());
    sc.initial_offset = nalgebra::Vector3::new(0.1, 0.1, 0.0);
    let mut s = Sim::new(cfg, sc, &mut rng).unwrap();
    for _ in 0..1000 {
        s.physics_step(&Command::default(), &mut rng);
    }
    assert_eq!(s.termination(), Some(scara_fault::sim::Termination::Diverged));
    assert!(s.state().is_finite() && s.residual().iter().all(|x| x.is_finite()));
}

#[test]
fn rbf_recurrence_matches_direct_gaussians() {
    let obs = scara_fault::observer::Observer::new(scara_fault::observer::ObserverConfig::default());
    let cfg = *obs.config();
    let k = cfg.centres;
    for x in [-40.0, -7.0, -3.1, -1.0, -0.2, 0.0, 0.33, 1.7, 3.0, 5.5, 25.0, 80.0] {
        let q = nalgebra::Vector3::new(x, -x, 0.3 + 0.01 * x);
        let qd = nalgebra::Vector3::new(0.5 * x, x, -0.1 * x);
        let b = obs.basis(&q, &qd);
        for j in 0..3 {
            for (span, val, row) in [(cfg.q_span[j], q[j], &b.q[j]), (cfg.qd_span[j], qd[j], &b.z[j])] {
                let delta = (span[1] - span[0]) / (k - 1) as f64;
                let sigma = (span[1] - span[0]) / k as f64 * cfg.width;
                for (i, &got) in row.iter().take(k).enumerate() {
                    let c = span[0] + i as f64 * delta;
                    let want = (-(val - c) * (val - c) / (sigma * sigma)).exp();
                    assert!(
                        (got - want).abs() <= 1e-12 * want.max(1e-300) + 1e-300,
                        "x={x} j={j} i={i}: {got} vs {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn isolating_the_faulty_joint_beats_naming_a_wrong_joint() {
    let f = [Fault::abrupt(FaultKind::Viscous, 0, 4.0, 1.0)];
    let run = |joints: Option<[bool; 3]>| {
        let (mut s, mut rng) = sim(&f);
        let mut sq = 0.0;
        for _ in 0..5000 {
            let cmd = match joints {
                Some(j) if s.alarm_adaptive().time.is_some() => Command { engage_joints: j, ..Default::default() },
                _ => Command::default(),
            };
            s.physics_step(&cmd, &mut rng);
            if s.time() >= 1.0 {
                let (qr, _, _) = s.reference_now();
                sq += (s.state().q[0] - qr[0]).powi(2);
            }
        }
        (sq.sqrt(), s.observer().h, *s.f_hat(), s.engaged_joints())
    };
    let (none, ..) = run(None);
    let (right, ..) = run(Some([true, false, false]));
    let (wrong, h, f_hat, joints) = run(Some([false, true, false]));
    assert!(none / right > 5.0, "right isolation: {none} vs {right}");
    // Through the coupling of M, accommodating joint 1 alone still offsets part of a
    // joint-0 fault, but naming the faulty joint does clearly better.
    assert!(wrong > 2.0 * right, "wrong isolation {wrong} should be worse than right {right}");
    assert_eq!(joints, [false, true, false]);
    assert_eq!((h[0], f_hat[0]), (0.0, 0.0), "joint 0 must not adapt when not named");
}

/// The reference and the disturbance advance by rotation between exact evaluations
/// (`Phasor3`): the reference a simulation tracks is the reference's `eval` at its
/// time to rounding over a long run, and exactly it every `ANCHOR` (64) steps.
#[test]
fn the_reference_a_sim_tracks_is_its_eval_to_rounding() {
    use nalgebra::Vector3;
    use scara_fault::reference::Reference;
    let mut rng = EnvRng::seed_from_u64(11);
    let sampled = SamplerConfig::randomized().sample(&mut rng, Some(false));
    let reference = Reference::Sinusoid {
        center: Vector3::new(0.1, 0.5, 0.3),
        amp: Vector3::new(0.8, 0.6, 0.1),
        omega: Vector3::new(1.3, 2.9, 7.7),
        phase: Vector3::new(0.4, -1.0, 2.0),
    };
    let mut sim = Sim::new(SimConfig::default(), Scenario { reference, ..sampled }, &mut rng).unwrap();
    let mut worst = 0.0f64;
    for _ in 0..30_000 {
        sim.physics_step(&Command::default(), &mut rng);
        let (q, v, a) = sim.reference_now();
        let (eq, ev, ea) = reference.eval(sim.time());
        let err = [(q - eq).amax(), (v - ev).amax(), (a - ea).amax()];
        assert!(err.iter().all(|&e| e < 1e-12), "step {}: {err:?}", sim.steps());
        if sim.steps() % 64 == 0 {
            assert_eq!(err, [0.0; 3], "step {} is an anchor", sim.steps());
        }
        worst = worst.max(err[0]);
    }
    assert_eq!(sim.steps(), 30_000, "the healthy run went on to the end");
    assert!(worst > 0.0, "between anchors the values are rotated, not evaluated");
}

#[test]
fn the_measurement_observation_is_the_sensors_reference_and_torque() {
    use scara_fault::{Action, ObsField, Observation};
    let diag = EnvConfig { role: Role::Isolator, ..Default::default() };
    let raw = EnvConfig { observation: Observation::Measurements, ..diag };
    let (mut a, mut b) = (Env::new(diag).unwrap(), Env::new(raw).unwrap());
    a.reset(Some(21), None, Some(false)).unwrap();
    b.reset(Some(21), None, Some(false)).unwrap();
    let (mut oa, mut ob) = (vec![0.0; diag.obs_dim()], vec![0.0; raw.obs_dim()]);
    let at = |cfg: &EnvConfig, field: ObsField| {
        let mut offset = 0;
        for &f in cfg.obs_fields() {
            if f == field {
                return offset;
            }
            offset += f.width();
        }
        panic!("{field:?} not in the observation")
    };
    for t in 0..150 {
        let act = Action::Isolate([t > 80, false, t > 120]);
        let (ra, rb) = (a.step(act).unwrap(), b.step(act).unwrap());
        assert_eq!(ra.reward.total().to_bits(), rb.reward.total().to_bits());
        a.write_obs(&mut oa);
        b.write_obs(&mut ob);
        let s = b.sim();
        let (qr, vr, ar) = s.reference_now();
        let fields = [
            (ObsField::MeasuredPosition, *s.q_measured()),
            (ObsField::MeasuredVelocity, *s.qd_measured()),
            (ObsField::ReferencePosition, qr),
            (ObsField::ReferenceVelocity, vr),
            (ObsField::ReferenceAcceleration, ar),
            (ObsField::CommandedTorque, *s.commanded_torque()),
        ];
        for (f, v) in fields {
            let k = at(&raw, f);
            assert_eq!(&ob[k..k + 3], v.as_slice(), "{f:?} at step {t}");
        }
        // The diagnostic observation's errors are these entries' differences, bit for bit.
        let (pe, ve) = (at(&diag, ObsField::PositionError), at(&diag, ObsField::VelocityError));
        let (mp, rp) = (at(&raw, ObsField::MeasuredPosition), at(&raw, ObsField::ReferencePosition));
        let (mv, rv) = (at(&raw, ObsField::MeasuredVelocity), at(&raw, ObsField::ReferenceVelocity));
        for j in 0..3 {
            assert_eq!(oa[pe + j].to_bits(), (ob[mp + j] - ob[rp + j]).to_bits());
            assert_eq!(oa[ve + j].to_bits(), (ob[mv + j] - ob[rv + j]).to_bits());
        }
        let (ea, eb) = (at(&diag, ObsField::EngagedJoints), at(&raw, ObsField::EngagedJoints));
        assert_eq!(oa[ea..ea + 3], ob[eb..eb + 3]);
    }
}

#[test]
fn the_isolation_score_reward_pays_a_detection_only_with_the_right_joints() {
    use scara_fault::env::RewardMode;
    use scara_fault::Action;
    let f = Fault { kind: FaultKind::Viscous, joint: 1, magnitude: 4.0, onset: 0.5, profile: Profile::Abrupt };
    let ret = |mode: RewardMode, named: [bool; 3], faults: &[Fault]| {
        let mut cfg = EnvConfig { role: Role::Isolator, ..Default::default() };
        cfg.reward.mode = mode;
        let mut e = Env::new(cfg).unwrap();
        e.reset(Some(3), Some(FaultSet::new(faults).unwrap()), None).unwrap();
        // Name `named` from 0.6 s on (after the onset), 500 steps of 10 ms.
        (0..500)
            .map(|t| e.step(Action::Isolate(if t >= 60 { named } else { [false; 3] })).unwrap().reward.total())
            .sum::<f64>()
    };
    let right = [false, true, false];
    let score = ret(RewardMode::Score, right, &[f]);
    assert!(score > 50.0, "{score}");
    assert!((ret(RewardMode::IsolationScore, right, &[f]) - score).abs() < 1e-9);
    // The wrong joint, or a superset: the same detection pays nothing.
    for named in [[true, false, false], [true, true, false]] {
        assert!((ret(RewardMode::Score, named, &[f]) - score).abs() < 1e-9);
        assert!(ret(RewardMode::IsolationScore, named, &[f]).abs() < 1e-9, "{named:?}");
    }
    // Healthy and never named: the full 100 in both modes.
    assert!((ret(RewardMode::IsolationScore, [false; 3], &[]) - 100.0).abs() < 1e-9);
    let mut cfg = EnvConfig::default();
    cfg.reward.mode = RewardMode::IsolationScore;
    assert!(Env::new(cfg).unwrap_err().to_string().contains("isolation_score"));
}
