//! Golden trajectories: the exact bits of seeded rollouts, pinned.
//!
//! The kernel computes every step with IEEE-754 `+ - * / sqrt` and its own `sin`, `cos`,
//! `exp` and normal sampler (`scara_fault::math`), never the platform libm, so a seed
//! gives the same bits on every x86-64 and aarch64 machine. These hashes were made on
//! x86-64 Linux; CI on any other machine must reproduce them. A change to the kernel's
//! arithmetic changes them on purpose: then update the constants below (run with
//! `--nocapture` to print the new values) and say so in the change, because every
//! published number moves with them.

use nalgebra::Vector3;
use rand::SeedableRng;
use scara_fault::role::MAX_OBS;
use scara_fault::{
    Action, Command, Env, EnvConfig, EnvRng, Fault, FaultKind, FaultSet, Role, SamplerConfig, Scenario, Sim, SimConfig,
};

/// FNV-1a over the little-endian bytes of the values: a hash that is the same on
/// every platform and Rust release (unlike `std`'s `DefaultHasher`).
struct Fnv(u64);
impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn f(&mut self, x: f64) {
        for b in x.to_bits().to_le_bytes() {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    fn v(&mut self, v: &Vector3<f64>) {
        v.iter().for_each(|&x| self.f(x));
    }
}

fn check(name: &str, got: u64, want: u64) {
    println!("{name}: {got:#018x}");
    assert_eq!(got, want, "{name}: golden hash {got:#018x}, pinned {want:#018x} (see this file's header)");
}

/// Physics steps of randomised scenarios (noise, friction, disturbance, a fault),
/// detection then accommodation, every internal signal hashed.
#[test]
fn golden_sim_trajectories() {
    let mut h = Fnv::new();
    let mut rng = EnvRng::seed_from_u64(2026);
    for ep in 0..6 {
        let mut sc = SamplerConfig::randomized().sample(&mut rng, Some(ep % 3 == 0));
        if ep == 1 {
            sc = Scenario { faults: FaultSet::new(&[Fault::abrupt(FaultKind::Stribeck, 1, 2.0, 0.4)]).unwrap(), ..sc };
        }
        let mut sim = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
        for k in 0..3000 {
            let cmd = Command { engage: k >= 1500, ..Default::default() };
            sim.physics_step(&cmd, &mut rng);
            h.v(&sim.state().q);
            h.v(&sim.state().qd);
            h.v(sim.residual());
            h.v(sim.adaptive_threshold());
            h.v(sim.f_hat());
            h.v(&sim.observer().h);
            h.v(sim.kinematic_residual());
            h.v(&sim.bank().torque_residual());
        }
        h.f(sim.alarm().time.unwrap_or(-1.0));
    }
    check("sim", h.0, 0x5f4e_ab91_00cc_4f99);
}

/// As [`golden_sim_trajectories`] at settings away from every default that enters the
/// step's arithmetic (threshold safety and noise factor, floors, filter rate, kinematic
/// gain, observer gains, step): a factor dropped from one code path cannot hide behind
/// a default of 1 or 0 (removing `* safety` from the threshold's value passes the
/// default-settings hash).
#[test]
fn golden_sim_trajectories_at_non_default_settings() {
    let mut cfg = SimConfig { dt: 8e-4, frame_skip: 7, ..SimConfig::default() };
    cfg.threshold.safety = 1.37;
    cfg.threshold.noise_sigmas = 4.5;
    cfg.threshold.floor = 0.0031;
    cfg.threshold.rho = 0.02;
    cfg.threshold.kinematic_gain = 35.0;
    cfg.threshold.kinematic_floor = 2.5e-4;
    cfg.threshold.torque_filter = 30.0;
    cfg.threshold.torque_floor = 0.07;
    cfg.observer.gamma = Vector3::new(25.0, 25.0, 15.0);
    cfg.validate().unwrap();
    let mut h = Fnv::new();
    let mut rng = EnvRng::seed_from_u64(7);
    for ep in 0..4 {
        let sc = SamplerConfig::randomized().sample(&mut rng, Some(ep == 0));
        let mut sim = Sim::new(cfg, sc, &mut rng).unwrap();
        for k in 0..3000 {
            let cmd = Command { engage: k >= 2000, ..Default::default() };
            sim.physics_step(&cmd, &mut rng);
            h.v(&sim.state().qd);
            h.v(sim.residual());
            h.v(sim.adaptive_threshold());
            h.v(sim.kinematic_residual());
            h.v(sim.kinematic_threshold());
            h.v(&sim.bank().torque_residual());
            h.v(&sim.bank().torque_threshold());
        }
        h.f(sim.alarm().time.unwrap_or(-1.0));
    }
    check("sim, non-default settings", h.0, 0xfc28_ae44_2f99_2e8d);
}

/// Env steps of every role (sampled scenarios and resets), observations and rewards hashed.
#[test]
fn golden_env_trajectories() {
    let mut h = Fnv::new();
    for role in [Role::Supervisor, Role::Isolator, Role::Controller] {
        let mut env = Env::new(EnvConfig { role, ..Default::default() }).unwrap();
        let mut obs = [0.0; MAX_OBS];
        for seed in 0..4 {
            env.reset(Some(seed), None, None).unwrap();
            for k in 0..300 {
                let action = match role {
                    Role::Supervisor => Action::Engage(k >= 150),
                    Role::Isolator => Action::Isolate([k >= 150, false, k >= 200]),
                    Role::Controller => Action::Correction(Vector3::new(0.2, -0.1, 0.05)),
                };
                let out = env.step(action).unwrap();
                h.f(out.reward.total());
                env.write_obs(&mut obs);
                obs.iter().for_each(|&x| h.f(x));
            }
        }
    }
    check("env", h.0, 0x2a23_9845_36de_4711);
}
