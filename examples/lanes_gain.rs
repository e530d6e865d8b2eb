//! What stepping four sub-envs' plants and model-side bounds in SIMD lanes gains in a
//! batch (no Python):
//! `cargo run --release --example lanes_gain -- [N]` alternates 40 runs with the lanes on
//! and off in one process (the bits are the same) and prints the medians, ns per
//! physics step of one sub-env, one thread.
use scara_fault::{Autoreset, BatchEnv, EnvConfig, ResetFaults};
use std::time::Instant;
fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(1024);
    let mut b = BatchEnv::new(EnvConfig::default(), n, 1, 500, Autoreset::NextStep).unwrap();
    let seeds: Vec<u64> = (0..n as u64).collect();
    b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
    let acts = vec![0.0; n];
    let steps = (100_000 / n).max(1);
    let mut t = [vec![], vec![]];
    for r in 0..40 {
        let off = r % 2 == 0;
        b.set_lanes(!off);
        let s = Instant::now();
        for _ in 0..steps {
            b.step(&acts).unwrap();
        }
        t[usize::from(off)].push(s.elapsed().as_secs_f64() * 1e9 / (steps * n * 10) as f64);
    }
    for v in t.iter_mut() {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    }
    println!(
        "N={n}: lanes on: median {:.1} ns (min {:.1}), lanes off: median {:.1} ns (min {:.1}): {:.3}x",
        t[0][10],
        t[0][0],
        t[1][10],
        t[1][0],
        t[1][10] / t[0][10]
    );
}
