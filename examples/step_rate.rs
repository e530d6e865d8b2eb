//! Cost of one physics step of the kernel (no Python): `cargo run --release --example
//! step_rate -- [detecting|accommodating|plant] [steps]`; prints ns per step (best of 5).
use rand::SeedableRng;
use scara_fault::{Command, EnvRng, Fault, FaultKind, FaultSet, SamplerConfig, Scenario, Sim, SimConfig};
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kind = args.get(1).map(String::as_str).unwrap_or("detecting");
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2_000_000);
    let engage = kind == "accommodating";
    let scenario = |rng: &mut EnvRng| {
        let sc = SamplerConfig::randomized().sample(rng, Some(true));
        if engage {
            Scenario { faults: FaultSet::new(&[Fault::abrupt(FaultKind::Viscous, 0, 4.0, 0.0)]).unwrap(), ..sc }
        } else {
            sc
        }
    };
    let cmd = Command { engage, ..Default::default() };
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let mut rng = EnvRng::seed_from_u64(12345);
        let mut sim = Sim::new(SimConfig::default(), scenario(&mut rng), &mut rng).unwrap();
        let t = Instant::now();
        for k in 0..steps {
            if k % 5000 == 4999 {
                sim = Sim::new(SimConfig::default(), scenario(&mut rng), &mut rng).unwrap();
            }
            sim.physics_step(&cmd, &mut rng);
        }
        std::hint::black_box(&sim);
        best = best.min(t.elapsed().as_secs_f64() * 1e9 / steps as f64);
    }
    println!("{kind}: {best:.1} ns per physics step");
}
