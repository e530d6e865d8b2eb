//! Profile target: N envs (default 1024), 1 thread, batch steps worth 1e7 physics
//! steps (`perf record` it): `cargo run --release --example batch_profile -- [N] [ENV_STEPS]`
//! (`ENV_STEPS`, default 1e6, env steps per timed round: a small value for
//! `valgrind --tool=callgrind`, whose instruction counts a noisy machine cannot blur).
use scara_fault::{Autoreset, BatchEnv, EnvConfig, ResetFaults};
use std::time::Instant;
fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(1024);
    let mut b = BatchEnv::new(EnvConfig::default(), n, 1, 500, Autoreset::NextStep).unwrap();
    let seeds: Vec<u64> = (0..n as u64).collect();
    b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
    let acts = vec![0.0; n];
    let total: usize = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(1_000_000);
    let steps = (total / n).max(1);
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        for _ in 0..steps {
            b.step(&acts).unwrap();
        }
        best = best.min(t.elapsed().as_secs_f64() * 1e9 / (steps as f64 * n as f64 * 10.0));
    }
    println!("N={n}: {best:.1} ns per physics step (best of 3)");
}
