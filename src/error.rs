//! The crate's single error type.

use thiserror::Error;

/// Everything that can go wrong in the kernel. Every variant names the offending
/// parameter and, where it applies, the range it must lie in, so that the Python
/// bindings can turn it into a `ValueError` a user can act on.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// A numeric parameter is outside its allowed range (or is not finite).
    #[error("{name} = {} is out of range: must be {allowed}", Num(*value))]
    OutOfRange {
        /// Parameter name as the user spells it (e.g. `m1`, `observer.gamma[2]`).
        name: String,
        /// The value that was given.
        value: f64,
        /// Human-readable allowed range (e.g. `> 0`, `in [0, 1]`).
        allowed: String,
    },
    /// A name (fault kind, preset, profile, role, ...) is not one the kernel knows.
    #[error("unknown {what} {given:?}: expected one of {expected}")]
    Unknown {
        /// What kind of name it is (e.g. `fault kind`).
        what: &'static str,
        /// The name that was given.
        given: String,
        /// The accepted names, comma-separated.
        expected: String,
    },
    /// An array argument has the wrong length.
    #[error("{name} has length {got}, expected {expected}")]
    Shape {
        /// Parameter name.
        name: String,
        /// Length that was given.
        got: usize,
        /// Length required.
        expected: usize,
    },
    /// An invalid combination of otherwise valid settings.
    #[error("{0}")]
    Invalid(String),
    /// A saved state could not be decoded, or decodes to a state the kernel would not
    /// reach (non-finite, out of range, inconsistent with its configuration).
    #[error("cannot restore state: {0}")]
    State(String),
    /// The kernel panicked (a bug): the environment that was stepping is in an unknown
    /// state and refuses to step until it is reset.
    #[error("internal error in the scara-fault kernel ({0}); the env must be reset before stepping again (please report this)")]
    Panicked(String),
}

/// The message of a caught panic.
pub(crate) fn panic_message(e: Box<dyn std::any::Any + Send>) -> String {
    e.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| e.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// A number as a message shows it: plain for ordinary magnitudes, in exponent form for
/// huge or tiny ones (`1e307`, not 308 digits).
pub(crate) struct Num(pub(crate) f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a.is_finite() && a != 0.0 && !(1e-4..1e9).contains(&a) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

/// Shorthand for `Result<T, scara_fault::Error>`.
pub type Result<T> = std::result::Result<T, Error>;

/// Check that `value` is finite and `> 0`.
pub(crate) fn positive(name: &str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::OutOfRange { name: name.into(), value, allowed: "finite and > 0".into() })
    }
}

/// Check that `value` is finite and `>= 0`.
pub(crate) fn non_negative(name: &str, value: f64) -> Result<()> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(Error::OutOfRange { name: name.into(), value, allowed: "finite and >= 0".into() })
    }
}

/// Check that `value` lies in the closed interval `[lo, hi]`.
pub(crate) fn in_range(name: &str, value: f64, lo: f64, hi: f64) -> Result<()> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(Error::OutOfRange { name: name.into(), value, allowed: format!("in [{}, {}]", Num(lo), Num(hi)) })
    }
}

/// Check that `value` lies in `(0, hi]`: the range of a positive parameter in which the
/// kernel's arithmetic stays finite (`hi` keeps products and squares far from overflow).
pub(crate) fn positive_at_most(name: &str, value: f64, hi: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 && value <= hi {
        Ok(())
    } else {
        Err(Error::OutOfRange { name: name.into(), value, allowed: format!("in (0, {}]", Num(hi)) })
    }
}

/// The largest gain, weight, rate or bound a configuration accepts: far beyond any
/// useful setting, and small enough that the kernel's products of such values with
/// states and with each other stay finite.
pub const MAX_SETTING: f64 = 1e6;

/// Check that `lo <= hi` for a sampling range, both finite.
pub(crate) fn ordered(name: &str, lo: f64, hi: f64) -> Result<()> {
    if lo.is_finite() && hi.is_finite() && lo <= hi {
        Ok(())
    } else {
        Err(Error::OutOfRange {
            name: format!("{name}[1]"),
            value: hi,
            allowed: format!("finite and >= {name}[0] = {lo}"),
        })
    }
}
