//! Thread scaling of the batched kernel (no Python): env steps/s at N = 64, 1024 and
//! 16384 for the pool on 1 and 2 threads, against this machine's ceiling for two
//! threads at that moment (two independent serial batches of N/2 envs on two plain
//! threads, no pool, no shared data). The three are measured alternately, best of 5,
//! because a VM's speed drifts within seconds.
//! `cargo run --release --example batch_scaling` (run it next to a competing process,
//! e.g. `yes > /dev/null &`, to see the busy-machine case).
use scara_fault::{Autoreset, BatchEnv, EnvConfig};
use std::time::Instant;

/// A batch of `n` envs on `threads` participants, reset with seeds `first..first + n`.
fn batch(n: usize, threads: usize, first: u64) -> BatchEnv {
    let mut b = BatchEnv::new(EnvConfig::default(), n, threads, 500, Autoreset::NextStep).unwrap();
    let seeds: Vec<u64> = (first..first + n as u64).collect();
    b.reset(Some(&seeds), None, scara_fault::ResetFaults::Sample, None).unwrap();
    b
}

/// Env steps/s of `steps` batch steps of `b`.
fn run(b: &mut BatchEnv, steps: usize) -> f64 {
    let acts = vec![0.0; b.len()];
    let t = Instant::now();
    for _ in 0..steps {
        b.step(&acts).unwrap();
    }
    (steps * b.len()) as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    for n in [64, 1024, 16384] {
        let steps = (200_000 / n).clamp(10, 2000);
        let (mut one, mut two) = (batch(n, 1, 0), batch(n, 2, 0));
        let mut halves = [batch(n / 2, 1, 0), batch(n / 2, 1, n as u64 / 2)];
        let mut best = [0.0f64; 3];
        for _ in 0..5 {
            best[0] = best[0].max(run(&mut one, steps));
            best[1] = best[1].max(run(&mut two, steps));
            let t = Instant::now();
            std::thread::scope(|s| {
                for h in halves.iter_mut() {
                    s.spawn(|| run(h, steps));
                }
            });
            best[2] = best[2].max((steps * n) as f64 / t.elapsed().as_secs_f64());
        }
        let [one, two, ceiling] = best;
        println!(
            "N={n:6}: 1 thread {one:7.0} env steps/s, 2 threads {two:7.0} ({:.2}x), \
             two independent halves {ceiling:7.0} ({:.2}x, the ceiling)",
            two / one,
            ceiling / one
        );
    }
}
