//! Profile target: N = 1024 envs, 1 thread, 1000 batch steps (`perf record` it).
use scara_fault::{Autoreset, BatchEnv, EnvConfig, ResetFaults};
use std::time::Instant;
fn main() {
    let n = 1024;
    let mut b = BatchEnv::new(EnvConfig::default(), n, 1, 500, Autoreset::NextStep).unwrap();
    let seeds: Vec<u64> = (0..n as u64).collect();
    b.reset(Some(&seeds), None, ResetFaults::Sample, None).unwrap();
    let acts = vec![0.0; n];
    let t = Instant::now();
    for _ in 0..1000 {
        b.step(&acts).unwrap();
    }
    println!("{:.1} ns per physics step", t.elapsed().as_secs_f64() * 1e9 / (1000.0 * n as f64 * 10.0));
}
