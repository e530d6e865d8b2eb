//! Every fault kind does something: on each joint, a fault of each kind moves the
//! episode away from its healthy twin (same seed, same noise, same commands). A kind
//! whose effect is deleted, or swallowed by a wildcard arm, fails here.

use scara_fault::role::MAX_OBS;
use scara_fault::{Action, Env, EnvConfig, Fault, FaultKind, FaultSet};

/// Observations of `steps` env steps (supervisor, never engaging) from `seed` with `faults`.
fn run(faults: FaultSet, seed: u64, steps: usize) -> Vec<[f64; MAX_OBS]> {
    let mut env = Env::new(EnvConfig::default()).unwrap();
    env.reset(Some(seed), Some(faults), None).unwrap();
    let mut out = Vec::with_capacity(steps);
    for _ in 0..steps {
        let o = env.step(Action::Engage(false)).unwrap();
        let mut obs = [0.0; MAX_OBS];
        env.write_obs(&mut obs);
        out.push(obs);
        if o.termination.is_some() {
            break;
        }
    }
    out
}

/// A magnitude at which the kind acts within the episode: the middle of its sampled
/// range, except for a saturation, whose limit must lie below the torques the
/// reference needs (its lowest accepted fraction of the limit).
fn magnitude(kind: FaultKind) -> f64 {
    let (lo, hi) = kind.default_magnitude();
    match kind.name() {
        "actuator_saturation" => kind.valid_magnitude().0.max(1e-3),
        _ => 0.5 * (lo + hi),
    }
}

#[test]
fn every_fault_kind_on_every_joint_moves_the_episode() {
    let (seed, steps, onset) = (17, 200, 0.5);
    let healthy = run(FaultSet::healthy(), seed, steps);
    let mut silent = Vec::new();
    for &kind in FaultKind::ALL {
        for joint in 0..3 {
            let fault = Fault::abrupt(kind, joint, magnitude(kind), onset);
            let faulty = run(FaultSet::new(&[fault]).unwrap(), seed, steps);
            // Identical up to the onset (the fault does nothing before it) ...
            let before = (onset / 0.01) as usize - 1;
            assert_eq!(
                faulty[..before].iter().map(|o| o.map(f64::to_bits)).collect::<Vec<_>>(),
                healthy[..before].iter().map(|o| o.map(f64::to_bits)).collect::<Vec<_>>(),
                "{} on joint {joint} acts before its onset",
                kind.name()
            );
            // ... and different after it.
            let moved = faulty.len() != healthy.len()
                || faulty.iter().zip(&healthy).any(|(a, b)| a.map(f64::to_bits) != b.map(f64::to_bits));
            if !moved {
                silent.push(format!("{} on joint {joint}", kind.name()));
            }
        }
    }
    assert!(silent.is_empty(), "these faults changed nothing: {silent:?}");
}
