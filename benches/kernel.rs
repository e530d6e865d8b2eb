//! Criterion benchmarks of the kernel: one physics step (plant alone, and plant +
//! faults + observer + controller, before and after accommodation engages) and one
//! env step (10 physics steps).

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::Vector3;
use rand::SeedableRng;
use scara_fault::lanes::{dispatch, rk4_plant_lanes, DynamicsX4, F64x4, Lane, LaneFn, PlantX4};
use scara_fault::plant::rk4_step;
use scara_fault::scenario::Uncertainty;
use scara_fault::{
    Action, ArmParams, Command, Env, EnvConfig, EnvRng, Fault, FaultKind, FaultSet, SamplerConfig, Scenario, Sim,
    SimConfig, State,
};
use std::hint::black_box;

/// One RK4 step of four arms without component forces, in the lanes `dispatch` picks.
struct Rk4<'a>(&'a PlantX4, &'a [State; 4]);

impl LaneFn for Rk4<'_> {
    type Out = [State; 4];
    #[inline(always)]
    fn call<L: Lane>(self) -> [State; 4] {
        rk4_plant_lanes::<L>(self.0, self.1, 1e-3, &|_, _, _, _| Vector3::zeros())
    }
}

fn kernel(c: &mut Criterion) {
    let arm = ArmParams::default().dynamics();
    let tau = Vector3::new(1.0, -0.5, -4.9);
    let mut s = State { q: Vector3::new(0.1, 0.5, 0.3), qd: Vector3::new(0.2, -0.1, 0.0) };
    c.bench_function("plant_rk4_step", |b| {
        b.iter(|| {
            s = rk4_step(black_box(&s), 1e-3, |_, q, qd| arm.forward_dynamics(q, qd, &tau));
        })
    });

    // Four arms with friction, the closure of `Sim::physics_step`: scalar, and in lanes.
    let arms = [1.0, 1.1, 1.2, 1.3].map(|m| ArmParams { m2: m, ..ArmParams::default() }.dynamics());
    let unc = Uncertainty {
        viscous: Vector3::new(0.2, 0.1, 1.0),
        coulomb: Vector3::new(0.1, 0.1, 0.5),
        ..Uncertainty::default()
    };
    let mut four = [s; 4];
    c.bench_function("plant_rk4_friction_x4_scalar", |b| {
        b.iter(|| {
            for (st, arm) in four.iter_mut().zip(&arms) {
                *st = rk4_step(black_box(st), 1e-3, |_, q, qd| {
                    let mut f = Vector3::zeros();
                    f += unc.friction(qd);
                    arm.forward_dynamics(q, qd, &(tau - f))
                });
            }
        })
    });
    let lane = |f: &dyn Fn(usize) -> f64| F64x4([0, 1, 2, 3].map(f));
    let p = PlantX4 {
        dynamics: DynamicsX4::gather(arms.each_ref()),
        drive: [0, 1, 2].map(|j| F64x4::splat(tau[j])),
        viscous: [0, 1, 2].map(|j| lane(&|_| unc.viscous[j])),
        coulomb: [0, 1, 2].map(|j| lane(&|_| unc.coulomb[j])),
        friction: [true; 4],
        component: [false; 4],
    };
    let mut four = [s; 4];
    c.bench_function("plant_rk4_friction_x4_lanes", |b| {
        b.iter(|| {
            four = dispatch(Rk4(black_box(&p), &four));
        })
    });

    let mut rng = EnvRng::seed_from_u64(0);
    let sc = SamplerConfig::randomized().sample(&mut rng, Some(true));
    let mut sim = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
    c.bench_function("physics_step_detecting", |b| {
        b.iter(|| {
            sim.physics_step(black_box(&Command::default()), &mut rng);
            if sim.time() > 5.0 {
                sim = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
            }
        })
    });

    let faults = FaultSet::new(&[Fault::abrupt(FaultKind::Viscous, 0, 4.0, 0.0)]).unwrap();
    let sc = Scenario { faults, ..sc };
    let mut sim = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
    let engage = Command { engage: true, ..Default::default() };
    c.bench_function("physics_step_accommodating", |b| {
        b.iter(|| {
            sim.physics_step(black_box(&engage), &mut rng);
            if sim.time() > 5.0 {
                sim = Sim::new(SimConfig::default(), sc, &mut rng).unwrap();
            }
        })
    });

    let mut env = Env::new(EnvConfig::default()).unwrap();
    env.reset(Some(1), None, None).unwrap();
    c.bench_function("env_step_10_physics_steps", |b| {
        b.iter(|| {
            let _ = black_box(env.step(Action::Engage(false)));
            if env.episode_steps() >= 500 {
                env.reset(None, None, None).unwrap();
            }
        })
    });
}

criterion_group!(benches, kernel);
criterion_main!(benches);
