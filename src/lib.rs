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

mod batch;
mod bench;
mod control;
mod env;
mod error;
mod faults;
mod info;
mod isolation;
mod obs;
mod observer;
mod plant;
mod reference;
mod role;
mod scenario;
mod sim;
mod threshold;

#[cfg(feature = "python")]
mod bindings;

pub use batch::{Autoreset, BatchEnv, Buffer, Outputs, Pool, ResetFaults, MAX_ENVS, TERMS_DIM};
pub use bench::{physics_steps_per_second, BenchKind};
pub use control::{accommodate, saturate, ControlConfig};
pub use env::{Env, EnvConfig, EnvRng, RewardConfig, RewardTerms, StepOutcome, OBS_BOUND};
pub use error::{Error, Result};
pub use faults::{
    class_name, smooth_sign, Fault, FaultClass, FaultKind, FaultSet, Profile, RegionVar, COULOMB_SMOOTHING, MAX_FAULTS,
};
pub use info::{truth_fields, InfoField, InfoKind, INFO_FIELDS, INFO_LEN, TRUTH_DIM};
pub use isolation::{
    BankInput, Decision, IsolationBank, CATEGORY_NAMES, FIT_DELAY, FIT_MEMORY, ROUGHNESS_FLOOR, ROUGHNESS_FRACTION,
    ROUGHNESS_WINDOW, SETTLE_TIME,
};
pub use obs::ObsField;
pub use observer::{Basis, Observer, ObserverConfig, MAX_CENTRES};
pub use plant::{apply_stops, rk4_step, ArmParams, State, Terms};
pub use reference::{Reference, WAYPOINTS};
pub use role::{Action, ActionSpace, Role, BOX_TOLERANCE, MAX_ACTION, MAX_OBS};
pub use scenario::{Preset, SamplerConfig, Scenario, Uncertainty, UncertaintyBounds};
pub use sim::{Alarm, Command, PeriodReport, Sim, SimConfig, Termination};
pub use threshold::{
    base_params, kinematic_noise_std, plant_box, velocity_noise_std, AdaptiveThreshold, KinematicObserver, ModelBound,
    ThresholdConfig, ThresholdKind,
};
