//! The batch's output buffers, declared once: the `outputs!` table below generates the
//! owned buffers ([`Outputs`]), one sub-env's rows (`Row`) and the raw view the
//! parallel step splits into disjoint rows (`Base`). The Python vector env binds NumPy
//! views of these buffers once, by name ([`Outputs::visit`]).

use crate::error::{Error, Result};

/// One buffer's data, as [`Outputs::visit`] hands it out.
#[derive(Clone, Copy, Debug)]
pub enum Buffer<'a> {
    /// A float buffer.
    F64(&'a [f64]),
    /// A flag buffer.
    Bool(&'a [bool]),
}

impl<'a> From<&'a [f64]> for Buffer<'a> {
    fn from(v: &'a [f64]) -> Self {
        Buffer::F64(v)
    }
}

impl<'a> From<&'a [bool]> for Buffer<'a> {
    fn from(v: &'a [bool]) -> Self {
        Buffer::Bool(v)
    }
}

/// A pointer shared by the chunks of one parallel step.
pub(crate) struct Ptr<T>(*mut T);
impl<T> Clone for Ptr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Ptr<T> {}
// SAFETY: each chunk touches a disjoint range of rows; `Pool::run` joins before returning.
unsafe impl<T> Send for Ptr<T> {}
unsafe impl<T> Sync for Ptr<T> {}

impl<T> Ptr<T> {
    pub(crate) fn new(p: *mut T) -> Self {
        Self(p)
    }

    /// # Safety
    /// `i` must be in bounds of the allocation `self` points into.
    pub(crate) unsafe fn at(self, i: usize) -> *mut T {
        // SAFETY: the caller guarantees that `i` is in bounds.
        unsafe { self.0.add(i) }
    }
}

fn zeroed<T: Clone + Default>(name: &str, len: usize) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len).map_err(|_| Error::OutOfRange {
        name: "num_envs".into(),
        value: len as f64,
        allowed: format!("small enough for the {name} buffer to fit in memory"),
    })?;
    v.resize(len, T::default());
    Ok(v)
}

macro_rules! outputs {
    ($d:ident; $($field:ident: $ty:ty, $width:expr, $doc:literal;)*) => {
        /// The batch's output buffers, row-major, one row per sub-env. Allocated once
        /// with the batch, never reallocated.
        #[derive(Clone, Debug)]
        pub struct Outputs {
            $(#[doc = $doc] pub $field: Vec<$ty>,)*
            obs_dim: usize,
        }

        /// One sub-env's rows of every buffer.
        pub(crate) struct Row<'a> {
            $(pub(crate) $field: &'a mut [$ty],)*
        }

        /// Raw base pointers of every buffer, split into rows by the parallel step.
        #[derive(Clone, Copy)]
        pub(crate) struct Base {
            $($field: Ptr<$ty>,)*
            obs_dim: usize,
        }

        impl Outputs {
            /// Zeroed buffers for `n` sub-envs with observations of `obs_dim` entries.
            pub(crate) fn new(n: usize, obs_dim: usize) -> Result<Self> {
                let $d = obs_dim;
                Ok(Self { $($field: zeroed(stringify!($field), n * ($width))?,)* obs_dim })
            }

            /// Call `f(name, row width, data)` for every buffer, in declaration order.
            pub fn visit(&self, mut f: impl FnMut(&'static str, usize, Buffer<'_>)) {
                let $d = self.obs_dim;
                $(f(stringify!($field), $width, Buffer::from(&self.$field[..]));)*
            }

            /// The names of the buffers, in declaration order.
            pub const NAMES: &'static [&'static str] = &[$(stringify!($field),)*];

            /// Pointers for [`Base::row`].
            pub(crate) fn base(&mut self) -> Base {
                Base { $($field: Ptr(self.$field.as_mut_ptr()),)* obs_dim: self.obs_dim }
            }

            /// Sub-env `i`'s rows (safe: borrows `self` mutably).
            pub(crate) fn row(&mut self, i: usize) -> Row<'_> {
                let $d = self.obs_dim;
                Row { $($field: &mut self.$field[i * ($width)..(i + 1) * ($width)],)* }
            }
        }

        impl Base {
            /// Sub-env `i`'s rows.
            ///
            /// # Safety
            /// `i` must be below the batch size, and no other live `Row` may be for `i`
            /// (the chunks of a parallel step own disjoint ranges of `i`).
            pub(crate) unsafe fn row<'a>(self, i: usize) -> Row<'a> {
                let $d = self.obs_dim;
                // SAFETY: the caller guarantees that row `i` is in bounds and unaliased.
                unsafe { Row { $($field: std::slice::from_raw_parts_mut(self.$field.0.add(i * ($width)), $width),)* } }
            }
        }
    };
}

outputs! { d;
    obs: f64, d, "`N x obs_dim` observations.";
    reward: f64, 1, "`N` rewards.";
    terminated: bool, 1, "`N` terminated flags.";
    truncated: bool, 1, "`N` truncated flags.";
    terms: f64, super::TERMS_DIM, "`N x TERMS_DIM` reward terms (`RewardTerms::NAMES`).";
    false_alarm: bool, 1, "`N` flags: this step engaged before any fault began (the single env's `info[\"false_alarm\"]`).";
    reset: bool, 1, "`N` flags: the sub-env was reset during this call (NEXT_STEP) or its episode ended and it was reset (SAME_STEP).";
    final_obs: f64, d, "`N x obs_dim` final observations (written for SAME_STEP ends only).";
    truth: f64, super::TRUTH_DIM, "`N x TRUTH_DIM` ground truth (written every step when enabled, else on demand).";
}
