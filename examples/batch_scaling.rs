//! Thread scaling of the batched kernel (no Python): env steps/s at N = 1024 for
//! 1 and 2 threads. `cargo run --release --example batch_scaling`
use scara_fault::{Actions, Autoreset, BatchEnv, EnvConfig, OwnedBuffers, ResetFaults};
use std::time::Instant;

fn main() {
    let n = 1024;
    let cfg = EnvConfig::default();
    for threads in [1, 2, 1, 2] {
        let mut b = BatchEnv::new(cfg, n, threads, 500, Autoreset::NextStep).unwrap();
        let mut out = OwnedBuffers::for_env(&b, false);
        let seeds: Vec<u64> = (0..n as u64).collect();
        b.reset(Some(&seeds), None, ResetFaults::Sample, None, &mut out.obs).unwrap();
        let acts = vec![0i64; n];
        let mut run = |steps: usize| {
            let t = Instant::now();
            for _ in 0..steps {
                b.step(Actions::Engage(&acts), out.buffers()).unwrap();
            }
            t.elapsed().as_secs_f64()
        };
        run(20);
        let dt = run(300);
        println!("threads={threads}: {:.0} env steps/s", 300.0 * n as f64 / dt);
    }
}
