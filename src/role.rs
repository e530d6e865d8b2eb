//! The agent roles, declared once: for each role its name, its observation fields
//! (`crate::obs`) and its action space. The Python package reads this table through
//! `_core.ROLES` and builds its spaces, names and docs from it; actions are validated
//! here, for the single and the batched env alike.
//!
//! Adding a role is one row of the `roles!` table below (plus what the role *does*, in
//! `Env::step`).

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Num, Result};
use crate::obs::{
    obs_len, ObsField, Observation, CONTROLLER_FIELDS, CONTROLLER_MEASUREMENTS, CONTROLLER_WITH_ERRORS,
    ISOLATOR_FIELDS, ISOLATOR_MEASUREMENTS, ISOLATOR_WITH_ERRORS, SUPERVISOR_FIELDS, SUPERVISOR_MEASUREMENTS,
    SUPERVISOR_WITH_ERRORS,
};

/// A role's action space, in Gymnasium's terms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ActionSpace {
    /// `Discrete(n)`: one integer in `[0, n)`.
    Discrete {
        /// Number of actions.
        n: u32,
    },
    /// `MultiBinary(n)`: `n` flags, each 0 or 1.
    MultiBinary {
        /// Number of flags.
        n: usize,
    },
    /// `Box(low, high, (dim,), float32)`.
    Box {
        /// Lower bound of every entry.
        low: f64,
        /// Upper bound of every entry.
        high: f64,
        /// Number of entries.
        dim: usize,
    },
}

impl ActionSpace {
    /// Entries of one action in a flat buffer (1 for `Discrete`).
    pub const fn width(self) -> usize {
        match self {
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::MultiBinary { n } => n,
            ActionSpace::Box { dim, .. } => dim,
        }
    }

    /// Gymnasium's class name: `"Discrete"`, `"MultiBinary"` or `"Box"`.
    pub fn kind(self) -> &'static str {
        match self {
            ActionSpace::Discrete { .. } => "Discrete",
            ActionSpace::MultiBinary { .. } => "MultiBinary",
            ActionSpace::Box { .. } => "Box",
        }
    }

    /// The NumPy dtype kinds (`dtype.kind`) an action array may have, as the space's
    /// `contains` accepts them: integers for `Discrete` (and bools in a batch, which
    /// Gymnasium's batched `MultiDiscrete` casts), any number for `MultiBinary` (SB3,
    /// RLlib and PufferLib send floats) and `Box`.
    pub fn dtype_kinds(self, batched: bool) -> &'static str {
        match self {
            ActionSpace::Discrete { .. } if batched => "biu",
            ActionSpace::Discrete { .. } => "iu",
            ActionSpace::MultiBinary { .. } | ActionSpace::Box { .. } => "biuf",
        }
    }

    /// The values of a `Discrete` space in words (`"0 or 1"`, `"in [0, 4]"`).
    pub fn allowed_values(self) -> String {
        match self {
            ActionSpace::Discrete { n: 2 } => "0 or 1".into(),
            ActionSpace::Discrete { n } => format!("in [0, {}]", n - 1),
            _ => self.allowed(),
        }
    }

    /// The allowed values, as an error message says them.
    pub fn allowed(self) -> String {
        match self {
            ActionSpace::Discrete { n } => format!("{} (Discrete({n}))", self.allowed_values()),
            ActionSpace::MultiBinary { n } => format!("0 or 1 (MultiBinary({n}))"),
            ActionSpace::Box { low, high, .. } => format!("finite (clipped to [{}, {}])", Num(low), Num(high)),
        }
    }

    /// Check one flat action's values; on failure the index of the first bad entry.
    fn check(self, values: &[f64]) -> std::result::Result<(), usize> {
        let bad = match self {
            ActionSpace::Discrete { n } => values.iter().position(|&x| !(x >= 0.0 && x < n as f64 && x.fract() == 0.0)),
            ActionSpace::MultiBinary { .. } => values.iter().position(|&x| x != 0.0 && x != 1.0),
            // Any finite value: clipped to the bounds as MuJoCo clamps a control to its
            // range (a Gaussian policy's samples fall outside it).
            ActionSpace::Box { .. } => values.iter().position(|&x| !x.is_finite()),
        };
        bad.map_or(Ok(()), Err)
    }
}

/// An agent action, validated against its role's space.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    /// Supervisor role: engage accommodation (true) or not yet (false).
    Engage(bool),
    /// Controller role: normalised correction in `[-1, 1]³`.
    Correction(Vector3<f64>),
    /// Isolator role: engage accommodation on these joints.
    Isolate([bool; 3]),
}

impl Action {
    /// The flat values of this action (the inverse of [`Role::action`]): the first
    /// `n` entries of the array, `n` returned alongside.
    pub fn to_values(self) -> ([f64; MAX_ACTION], usize) {
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let mut v = [0.0; MAX_ACTION];
        let n = match self {
            Action::Engage(e) => {
                v[0] = flag(e);
                1
            }
            Action::Isolate(j) => {
                for (x, b) in v.iter_mut().zip(j) {
                    *x = flag(b);
                }
                3
            }
            Action::Correction(a) => {
                v[..3].copy_from_slice(a.as_slice());
                3
            }
        };
        (v, n)
    }
}

macro_rules! roles {
    ($($variant:ident => $name:literal, $fields:ident, $raw:ident, $errors:ident, $space:expr, supervising: $sup:literal, $doc:literal;)*) => {
        /// What the agent controls.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
        pub enum Role { $(#[doc = $doc] $variant,)* }

        impl Role {
            /// Every role, in declaration order.
            pub const ALL: &'static [Role] = &[$(Role::$variant,)*];

            /// The role's name.
            pub fn name(self) -> &'static str { match self { $(Role::$variant => $name,)* } }

            /// One-line description.
            pub fn doc(self) -> &'static str { match self { $(Role::$variant => $doc,)* } }

            /// The fields of the role's default (`"diagnostic"`) observation, in order.
            pub fn obs_fields(self) -> &'static [ObsField] { match self { $(Role::$variant => $fields,)* } }

            /// Length of the default observation vector.
            pub const fn obs_dim(self) -> usize { match self { $(Role::$variant => obs_len($fields),)* } }

            /// The fields of the role's observation of kind `o`, in order.
            pub const fn obs_fields_in(self, o: Observation) -> &'static [ObsField] {
                match (self, o) {
                    $((Role::$variant, Observation::Diagnostic) => $fields,
                      (Role::$variant, Observation::Measurements) => $raw,
                      (Role::$variant, Observation::MeasurementsAndErrors) => $errors,)*
                }
            }

            /// Length of the observation vector of kind `o`.
            pub const fn obs_dim_in(self, o: Observation) -> usize { obs_len(self.obs_fields_in(o)) }

            /// The action space.
            pub const fn action_space(self) -> ActionSpace { match self { $(Role::$variant => $space,)* } }

            /// Whether the agent decides when (and where) accommodation engages: such a
            /// role is scored by the benchmark (detection, delay, false alarms) and may
            /// take `reward_mode = "score"`; the others act on the torque.
            pub const fn supervising(self) -> bool { match self { $(Role::$variant => $sup,)* } }
        }
    };
}

roles! {
    Supervisor => "supervisor", SUPERVISOR_FIELDS, SUPERVISOR_MEASUREMENTS, SUPERVISOR_WITH_ERRORS, ActionSpace::Discrete { n: 2 }, supervising: true,
        "The kernel's controller tracks the reference and the observer runs; the agent decides when accommodation (the adaptive laws + eq. 17) engages: 0 = keep monitoring, 1 = engage (latched until reset).";
    Isolator => "isolator", ISOLATOR_FIELDS, ISOLATOR_MEASUREMENTS, ISOLATOR_WITH_ERRORS, ActionSpace::MultiBinary { n: 3 }, supervising: true,
        "As the supervisor, but the action names the faulty joint(s): accommodation engages on the named joints; the set replaces the previous one each step.";
    Controller => "controller", CONTROLLER_FIELDS, CONTROLLER_MEASUREMENTS, CONTROLLER_WITH_ERRORS, ActionSpace::Box { low: -1.0, high: 1.0, dim: 3 }, supervising: false,
        "The agent adds a normalised torque correction (scaled by action_scale) to the nominal controller; the adaptive laws start at the kernel's alarm so that the observer's fault estimates are observable.";
}

/// The longest observation of any role (for stack buffers).
pub const MAX_OBS: usize = {
    let mut m = 0;
    let mut i = 0;
    while i < Role::ALL.len() {
        let mut k = 0;
        while k < Observation::ALL.len() {
            let d = Role::ALL[i].obs_dim_in(Observation::ALL[k]);
            if d > m {
                m = d;
            }
            k += 1;
        }
        i += 1;
    }
    m
};

/// The widest action of any role.
pub const MAX_ACTION: usize = {
    let mut m = 0;
    let mut i = 0;
    while i < Role::ALL.len() {
        let w = Role::ALL[i].action_space().width();
        if w > m {
            m = w;
        }
        i += 1;
    }
    m
};

impl Role {
    /// Parse a role name.
    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL.iter().copied().find(|r| r.name() == name).ok_or_else(|| Error::Unknown {
            what: "role",
            given: name.into(),
            expected: Self::ALL.iter().map(|r| r.name()).collect::<Vec<_>>().join(", "),
        })
    }

    /// Validate one flat action (`action_space().width()` entries) and turn it into an
    /// [`Action`]; the error names `name` (and the entry, for a vector action) and the
    /// allowed values. A `Box` action is clipped to its bounds (any finite value is
    /// accepted; NaN and infinities are refused).
    pub fn action(self, values: &[f64], name: &str) -> Result<Action> {
        let space = self.action_space();
        if values.len() != space.width() {
            return Err(Error::Shape { name: name.into(), got: values.len(), expected: space.width() });
        }
        if let Err(k) = space.check(values) {
            let name = if space.width() == 1 { name.to_string() } else { format!("{name}[{k}]") };
            return Err(Error::OutOfRange { name, value: values[k], allowed: space.allowed() });
        }
        Ok(self.action_unchecked(values))
    }

    /// [`Role::action`] for values already checked.
    pub(crate) fn action_unchecked(self, v: &[f64]) -> Action {
        match self {
            Role::Supervisor => Action::Engage(v[0] != 0.0),
            Role::Isolator => Action::Isolate([v[0] != 0.0, v[1] != 0.0, v[2] != 0.0]),
            Role::Controller => Action::Correction(Vector3::new(v[0], v[1], v[2]).map(|x| x.clamp(-1.0, 1.0))),
        }
    }

    /// Check a batch of flat actions (`n` rows of `action_space().width()`), naming the
    /// first bad one `actions[i]` / `actions[i, j]`.
    pub fn check_actions(self, actions: &[f64], n: usize) -> Result<()> {
        let space = self.action_space();
        let w = space.width();
        if actions.len() != n * w {
            return Err(Error::Shape { name: "actions".into(), got: actions.len(), expected: n * w });
        }
        for (i, row) in actions.chunks_exact(w).enumerate() {
            if let Err(k) = space.check(row) {
                let name = if w == 1 { format!("actions[{i}]") } else { format!("actions[{i}, {k}]") };
                return Err(Error::OutOfRange { name, value: row[k], allowed: space.allowed() });
            }
        }
        Ok(())
    }

    /// True when `action` is of this role's kind.
    pub fn accepts(self, action: &Action) -> bool {
        matches!(
            (self, action),
            (Role::Supervisor, Action::Engage(_))
                | (Role::Isolator, Action::Isolate(_))
                | (Role::Controller, Action::Correction(_))
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_agree_with_the_field_table() {
        for &role in Role::ALL {
            let n: usize = role.obs_fields().iter().map(|f| f.width()).sum();
            assert_eq!(n, role.obs_dim());
            assert!(role.obs_dim() <= MAX_OBS && role.action_space().width() <= MAX_ACTION);
            assert_eq!(Role::from_name(role.name()).unwrap(), role);
            for &o in Observation::ALL {
                let n: usize = role.obs_fields_in(o).iter().map(|f| f.width()).sum();
                assert_eq!(n, role.obs_dim_in(o));
                assert!(role.obs_dim_in(o) <= MAX_OBS);
                assert_eq!(Observation::from_name(o.name()).unwrap(), o);
            }
            // "RL alone": no field of the observer, its thresholds or the bank.
            let plain = |f: &ObsField| {
                use ObsField::*;
                !role.obs_fields().contains(f) || matches!(f, Engaged | EngagedJoints | PositionError | VelocityError)
            };
            for o in [Observation::Measurements, Observation::MeasurementsAndErrors] {
                assert!(role.obs_fields_in(o).iter().all(plain), "{o:?}");
            }
        }
        assert!(Observation::from_name("raw").is_err());
    }

    #[test]
    fn actions_are_checked_against_the_space() {
        let s = Role::Supervisor;
        assert_eq!(s.action(&[1.0], "action").unwrap(), Action::Engage(true));
        let e = s.action(&[2.0], "action").unwrap_err().to_string();
        assert!(e.contains("action = 2") && e.contains("Discrete(2)"), "{e}");
        assert!(s.action(&[0.5], "action").is_err());
        let i = Role::Isolator;
        assert_eq!(i.action(&[1.0, 0.0, 1.0], "action").unwrap(), Action::Isolate([true, false, true]));
        let e = i.action(&[1.0, 0.5, 1.0], "action").unwrap_err().to_string();
        assert!(e.contains("action[1] = 0.5"), "{e}");
        let c = Role::Controller;
        assert!(c.action(&[1.0 + 1e-7, -1.0, 0.0], "action").is_ok());
        let e = c.action(&[0.0, f64::NAN, 0.0], "action").unwrap_err().to_string();
        assert!(e.contains("action[1]") && e.contains("finite"), "{e}");
        assert!(c.action(&[0.0, 0.0], "action").is_err());
        // Outside the box: clipped, as MuJoCo clamps a control to its range.
        assert!(c.check_actions(&[0.0, 0.0, 0.0, 0.0, 2.0, 0.0], 2).is_ok());
        assert_eq!(c.action(&[2.0, -7.5, 0.3], "action").unwrap(), Action::Correction(Vector3::new(1.0, -1.0, 0.3)));
        let e = c.check_actions(&[0.0, 0.0, 0.0, 0.0, f64::INFINITY, 0.0], 2).unwrap_err().to_string();
        assert!(e.contains("actions[1, 1] = inf") && e.contains("clipped to [-1, 1]"), "{e}");
        assert!(!c.accepts(&Action::Engage(true)));
    }
}
