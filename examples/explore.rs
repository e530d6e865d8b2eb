//! Scratch: print detection and RMSE for the paper faults (used while tuning).
use rand::SeedableRng;
use scara_fault::*;

fn run(faults: &[Fault], engage: bool) -> (Option<f64>, [f64; 3], f64) {
    let set = FaultSet::new(faults).unwrap();
    let mut rng = EnvRng::seed_from_u64(3);
    let mut sim = Sim::new(SimConfig::default(), Scenario::exact(set), &mut rng).unwrap();
    let onset = faults.first().map(|f| f.onset).unwrap_or(f64::INFINITY);
    let mut sq = [0.0; 3];
    let mut n = 0.0;
    let mut maxe: f64 = 0.0;
    let mut maxtau: f64 = 0.0;
    for _ in 0..5000 {
        let cmd = Command { engage: engage && sim.alarm_adaptive().time.is_some(), ..Default::default() };
        sim.physics_step(&cmd, &mut rng);
        maxtau = maxtau.max(sim.commanded_torque().amax());
        if sim.time() > onset + 0.5 {
            let (qr, _, _) = sim.reference_now();
            let e = sim.state().q - qr;
            for j in 0..3 {
                sq[j] += e[j] * e[j];
            }
            n += 1.0;
        }
        if sim.time() < onset {
            maxe = maxe.max(sim.residual().amax());
        }
    }
    println!(
        "  H={:?} maxtau={maxtau:.2} pre-onset max|e0|={maxe:.2e} term={:?}",
        sim.observer().h.as_slice(),
        sim.termination()
    );
    (sim.alarm_adaptive().time, sq.map(|s| (s / n).sqrt()), maxe)
}

fn main() {
    let cases = [
        ("viscous j0", Fault::abrupt(FaultKind::Viscous, 0, 4.0, 1.0)),
        ("coulomb j1", Fault::abrupt(FaultKind::Coulomb, 1, 2.0, 1.0)),
        ("actuator j2", Fault::abrupt(FaultKind::ActuatorGain, 2, 0.5, 1.0)),
        ("actuator j0", Fault::abrupt(FaultKind::ActuatorGain, 0, 0.5, 1.0)),
        ("viscous j2", Fault::abrupt(FaultKind::Viscous, 2, 4.0, 1.0)),
    ];
    println!("healthy");
    run(&[], false);
    for (name, f) in cases {
        println!("{name}");
        let (t, a, _) = run(&[f], true);
        let (_, b, _) = run(&[f], false);
        println!(
            "  detect {:?}  rmse FTC {:?}  noFTC {:?} ratio {:?}",
            t.map(|t| t - 1.0),
            a,
            b,
            [b[0] / a[0], b[1] / a[1], b[2] / a[2]]
        );
    }
}
