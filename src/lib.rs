//! # scara-fault
//!
//! The simulation kernel of the `scara-fault` reinforcement-learning environment: a
//! three-link RRP SCARA arm with randomised fault injection, the RBF-network
//! detection/approximation observer, fixed and adaptive detection thresholds and the
//! analytic fault-tolerant controller (computed torque + accommodation) of
//! Khireddine & Ouarhlent, made physically consistent (the README's "Deviations from the
//! printed paper"), with detection thresholds that are bounds, a kinematic residual for
//! sensor faults and an isolation bank (`docs/theory.md`).
//!
//! Everything here is plain Rust, allocation-free per step and usable without Python;
//! the PyO3 bindings live behind the `python` feature.
//!
//! ```
//! use scara_fault::{Fault, FaultKind, FaultSet, Scenario, Sim, SimConfig, Command, EnvRng};
//! use rand::SeedableRng;
//! let faults = FaultSet::new(&[Fault::abrupt(FaultKind::Viscous, 0, 4.0, 0.5)]).unwrap();
//! let mut rng = EnvRng::seed_from_u64(1);
//! let mut sim = Sim::new(SimConfig::default(), Scenario::exact(faults), &mut rng).unwrap();
//! for _ in 0..100 {
//!     sim.step_period(&Command::default(), &mut rng);
//! }
//! let alarm = sim.alarm_adaptive().time.expect("fault detected");
//! assert!(alarm >= 0.5 && alarm < 0.55);
//! ```

#![warn(missing_docs)]

//! ## Where things are
//!
//! The crate root re-exports the types every user needs (an env, a batch, a role, a
//! scenario, a fault); everything else lives in a module named for what it holds:
//!
//! | module | holds |
//! |---|---|
//! | [`plant`] | arm parameters, `M`, `V`, `G`, forward dynamics, energy, RK4, end stops |
//! | [`faults`] | the fault-kind table, profiles, the fault set |
//! | [`scenario`] | scenarios, modelling uncertainty and its bounds, presets, the sampler |
//! | [`reference`](mod@reference) | reference trajectories |
//! | [`observer`] | the RBF observer and its adaptive laws |
//! | [`threshold`] | the uncertainty bound and the adaptive / kinematic thresholds |
//! | [`isolation`] | the isolation bank |
//! | [`control`] | computed torque, accommodation, saturation |
//! | [`math`] | deterministic `sin`/`cos`/`exp` and the normal sampler (no platform libm) |
//! | [`sim`] | one simulation: physics step, control period, alarms |
//! | [`role`], [`obs`], [`info`] | the role table, the observation fields, the info table |
//! | [`env`](mod@env) | the RL environment: rewards, seeding, resets, observations |
//! | [`batch`] | many envs in one call, their output buffers, the worker pool |

pub mod batch;
/// The throughput workloads `make bench` and the examples time (through the bindings'
/// `_core.bench_physics` / `_core.bench_stages`). Not a stable API.
#[doc(hidden)]
pub mod bench;
pub mod codec;
pub mod control;
pub mod env;
mod error;
pub mod faults;
pub mod info;
pub mod isolation;
// Four sub-envs at once: the lane types and the lanes' drivers of the kernels. Not part
// of the API: public only with the `internals` feature (the criterion bench times the
// lane plant).
#[cfg(feature = "internals")]
pub mod lanes;
#[cfg(not(feature = "internals"))]
mod lanes;
pub mod math;
pub mod obs;
pub mod observer;
pub mod plant;
pub mod profile;
pub mod reference;
pub mod role;
pub mod scenario;
pub mod sim;
pub mod threshold;

#[cfg(feature = "python")]
mod bindings;

pub use batch::{
    Autoreset, BatchEnv, EpisodeSums, NativePolicy, Outputs, ResetFaults, RolloutOut, Trace, MAX_ENVS, MAX_POLICIES,
};
pub use env::{Env, EnvConfig, EnvRng, StepOutcome};
pub use error::{Error, Result};
pub use faults::{Fault, FaultKind, FaultSet, Profile};
pub use obs::{ObsField, Observation};
pub use plant::{ArmParams, State};
pub use profile::StageProfile;
pub use role::{Action, ActionSpace, Role};
pub use scenario::{Preset, SamplerConfig, Scenario, STOP_MARGIN};
pub use sim::{Command, Sim, SimConfig};
