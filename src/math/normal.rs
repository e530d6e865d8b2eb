//! The standard normal distribution by the ziggurat method, as `rand_distr`'s
//! `StandardNormal` (Doornik 2005; same tables, same use of the random stream), with
//! the two rare branches that call the platform libm there (`exp` in the wedge test,
//! about 1 % of draws, and `ln` in the tail, about 0.03 %) computed deterministically:
//! [`super::exp`] and the `libm` crate's `log`.

use rand::distr::Open01;
use rand::{Rng, RngExt};

use super::ziggurat_tables::{ZIG_NORM_F, ZIG_NORM_R, ZIG_NORM_X};

/// One draw of `N(0, 1)`.
///
/// ```
/// use rand::SeedableRng;
/// let mut rng = scara_fault::EnvRng::seed_from_u64(3);
/// let x: Vec<f64> = (0..20_000).map(|_| scara_fault::math::standard_normal(&mut rng)).collect();
/// let mean = x.iter().sum::<f64>() / x.len() as f64;
/// let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / x.len() as f64;
/// assert!(mean.abs() < 0.03 && (var - 1.0).abs() < 0.03);
/// ```
#[inline(always)]
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    // The first try inline (it returns ~99 % of draws), the rest out of line: the
    // whole loop inline would load its constants and save registers on every call.
    let bits = rng.next_u64();
    let (i, u, x) = layer_draw(bits);
    if x.abs() < ZIG_NORM_X[i + 1] {
        return x;
    }
    rejected(rng, i, u, x)
}

/// Layer `i`, `u` in `[-1, 1)` and the candidate `x = u x_i` of one 64-bit draw: the 8
/// low bits pick the layer, the 52 high bits make `u`.
#[inline(always)]
fn layer_draw(bits: u64) -> (usize, f64, f64) {
    let i = bits as usize & 0xff;
    let u = f64::from_bits((bits >> 12) | (1024u64 << 52)) - 3.0;
    (i, u, u * ZIG_NORM_X[i])
}

/// Most tries of the ziggurat's loops before they give up and return a value of the
/// distribution's support. A sound generator never gets near it (each try is rejected
/// with probability about 0.01 in the layers and under 0.1 in the tail, so 64 tries
/// in a row happen with probability below 1e-64); a degenerate stream (a generator
/// that repeats one number) would otherwise spin forever.
pub const MAX_TRIES: u32 = 64;

/// The ziggurat after a first candidate outside its layer's rectangle: the base
/// layer's tail, the wedge test, then new draws (the loop of `rand_distr`, bounded by
/// [`MAX_TRIES`]).
#[cold]
#[inline(never)]
fn rejected<R: Rng + ?Sized>(rng: &mut R, mut i: usize, mut u: f64, mut x: f64) -> f64 {
    for _ in 0..MAX_TRIES {
        if i == 0 {
            return tail(rng, u);
        }
        let f: f64 = rng.random();
        if ZIG_NORM_F[i + 1] + (ZIG_NORM_F[i] - ZIG_NORM_F[i + 1]) * f < super::exp(-x * x / 2.0) {
            return x;
        }
        (i, u, x) = layer_draw(rng.next_u64());
        if x.abs() < ZIG_NORM_X[i + 1] {
            return x;
        }
    }
    x
}

/// A draw beyond `ZIG_NORM_R` (Marsaglia's tail method), on the side of `u`; after
/// [`MAX_TRIES`] rejections, the tail's start.
#[cold]
fn tail<R: Rng + ?Sized>(rng: &mut R, u: f64) -> f64 {
    let mut x = 1.0f64;
    let mut y = 0.0f64;
    let mut tries = 0;
    while -2.0 * y < x * x {
        if tries == MAX_TRIES {
            x = 0.0;
            break;
        }
        tries += 1;
        let x_: f64 = rng.sample(Open01);
        let y_: f64 = rng.sample(Open01);
        x = libm::log(x_) / ZIG_NORM_R;
        y = libm::log(y_);
    }
    if u < 0.0 {
        x - ZIG_NORM_R
    } else {
        ZIG_NORM_R - x
    }
}

#[cfg(test)]
mod tests {
    use rand::rand_core::Infallible;
    use rand::{SeedableRng, TryRng};

    /// A degenerate generator that returns one number forever.
    struct Stuck(u64);
    impl TryRng for Stuck {
        type Error = Infallible;
        fn try_next_u32(&mut self) -> Result<u32, Infallible> {
            Ok(self.0 as u32)
        }
        fn try_next_u64(&mut self) -> Result<u64, Infallible> {
            Ok(self.0)
        }
        fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Infallible> {
            dst.fill(self.0 as u8);
            Ok(())
        }
    }

    /// The loops are bounded: a stream stuck on any of these words (0 sends every
    /// draw to the base layer's tail) returns a finite number instead of spinning.
    #[test]
    fn a_stuck_stream_cannot_hang_the_sampler() {
        for word in [0, 1, 0xff, u64::MAX, 0x8000_0000_0000_0000, 0x0123_4567_89ab_cd00] {
            let x = super::standard_normal(&mut Stuck(word));
            assert!(x.is_finite(), "word {word:#x}: {x}");
        }
    }
    use rand_distr::{Distribution, StandardNormal};

    /// The same stream as `rand_distr::StandardNormal`: identical draws except where
    /// that one's libm `exp`/`ln` and ours round differently (never in this sample).
    #[test]
    fn same_draws_as_rand_distr() {
        let mut a = crate::EnvRng::seed_from_u64(11);
        let mut b = crate::EnvRng::seed_from_u64(11);
        for _ in 0..200_000 {
            let x = super::standard_normal(&mut a);
            let y: f64 = StandardNormal.sample(&mut b);
            assert_eq!(x.to_bits(), y.to_bits());
        }
    }
}
