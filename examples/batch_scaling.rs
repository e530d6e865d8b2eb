//! Thread scaling of the batched kernel (no Python): env steps/s for 1 and 2 threads
//! at N = 64, 1024 and 16384, best of 3 runs each.
//! `cargo run --release --example batch_scaling` (run it next to a competing process,
//! e.g. `yes > /dev/null &`, to see the busy-machine case).
use scara_fault::{Autoreset, BatchEnv, EnvConfig, ResetFaults};
use std::time::Instant;

fn rate(n: usize, threads: usize) -> f64 {
    let cfg = EnvConfig::default();
    let mut b = BatchEnv::new(cfg, n, threads, 500, Autoreset::NextStep).unwrap();
    let seeds: Vec<u64> = (0..n as u64).collect();
    b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
    let acts = vec![0.0; n];
    let steps = (400_000 / n).clamp(20, 2000);
    let mut best = 0.0f64;
    for _ in 0..3 {
        let t = Instant::now();
        for _ in 0..steps {
            b.step(&acts).unwrap();
        }
        best = best.max(steps as f64 * n as f64 / t.elapsed().as_secs_f64());
    }
    best
}

fn main() {
    for n in [64, 1024, 16384] {
        let one = rate(n, 1);
        let two = rate(n, 2);
        println!("N={n:6}: 1 thread {one:9.0} env steps/s, 2 threads {two:9.0} ({:.2}x)", two / one);
    }
}
