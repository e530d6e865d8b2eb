//! Throughput measurements for `make bench`, timed inside Rust so that no FFI call
//! sits in the measured loop.

use std::time::Instant;

use nalgebra::Vector3;
use rand::SeedableRng;

use crate::env::{Env, EnvConfig, EnvRng};
use crate::error::{Error, Result};
use crate::faults::{Fault, FaultKind, FaultSet};
use crate::plant::{apply_stops, rk4_step, ArmParams, State};
use crate::role::Action;
use crate::scenario::{SamplerConfig, Scenario};
use crate::sim::{Command, Sim, SimConfig};

/// What a physics step includes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchKind {
    /// RK4 of the rigid-body dynamics with a held torque and the end stops.
    Plant,
    /// Plant + uncertainty + faults + observer + thresholds + computed torque, healthy
    /// randomised scenarios (detection stage).
    Detecting,
    /// As `Detecting` with a fault and accommodation engaged (adaptive laws + eq. 17).
    Accommodating,
    /// A single `Env` stepped in Rust with the default configuration (the vector env's
    /// workload: sampled scenarios, faults included, never engaging, a reset every 500
    /// steps) — what one sub-env of the vector env costs without the batch around it.
    Env,
}

impl BenchKind {
    /// Parse `"plant"`, `"detecting"` or `"accommodating"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "plant" => Ok(Self::Plant),
            "detecting" => Ok(Self::Detecting),
            "accommodating" => Ok(Self::Accommodating),
            "env" => Ok(Self::Env),
            _ => Err(Error::Unknown {
                what: "bench kind",
                given: name.into(),
                expected: "plant, detecting, accommodating, env".into(),
            }),
        }
    }
}

/// Physics steps per second on the calling thread over `steps` steps (1 ms each);
/// simulations restart every 5 s of simulated time, as episodes would.
pub fn physics_steps_per_second(kind: BenchKind, steps: u64) -> f64 {
    let mut rng = EnvRng::seed_from_u64(12345);
    let start;
    match kind {
        BenchKind::Plant => {
            let arm = ArmParams::default();
            // The per-episode constants computed once, as a simulation does.
            let dynamics = arm.dynamics();
            let mut s = State { q: Vector3::new(0.1, 0.5, 0.3), qd: Vector3::new(0.5, -0.3, 0.0) };
            let tau = Vector3::new(0.5, -0.2, -4.9);
            start = Instant::now();
            for _ in 0..steps {
                s = rk4_step(&s, 1e-3, |_, q, qd| dynamics.forward_dynamics(q, qd, &tau));
                apply_stops(&mut s, arm.l3);
            }
            std::hint::black_box(s);
        }
        BenchKind::Detecting | BenchKind::Accommodating => {
            let sampler = SamplerConfig::randomized();
            let engage = kind == BenchKind::Accommodating;
            let scenario = |rng: &mut EnvRng| {
                let sc = sampler.sample(rng, Some(true));
                if engage {
                    let f = FaultSet::new(&[Fault::abrupt(FaultKind::Viscous, 0, 4.0, 0.0)]).unwrap_or_default();
                    Scenario { faults: f, ..sc }
                } else {
                    sc
                }
            };
            let cmd = Command { engage, ..Default::default() };
            let mut sim = Sim::new(SimConfig::default(), scenario(&mut rng), &mut rng).ok();
            start = Instant::now();
            for k in 0..steps {
                if k % 5000 == 4999 {
                    sim = Sim::new(SimConfig::default(), scenario(&mut rng), &mut rng).ok();
                }
                if let Some(s) = sim.as_mut() {
                    s.physics_step(&cmd, &mut rng);
                }
            }
            std::hint::black_box(&sim);
        }
        BenchKind::Env => {
            let Ok(mut env) = Env::new(EnvConfig::default()) else { return 0.0 };
            let frame_skip = env.config().sim.frame_skip as u64;
            let mut seed = 0;
            if env.reset(Some(seed), None, None).is_err() {
                return 0.0;
            }
            start = Instant::now();
            for k in 0..steps.div_ceil(frame_skip) {
                if k % 500 == 499 {
                    seed += 1;
                    let _ = env.reset(Some(seed), None, None);
                }
                let _ = std::hint::black_box(env.step(Action::Engage(false)));
            }
            std::hint::black_box(&env);
            return (steps.div_ceil(frame_skip) * frame_skip) as f64 / start.elapsed().as_secs_f64();
        }
    }
    steps as f64 / start.elapsed().as_secs_f64()
}
