//! Thread scaling of the batched kernel (no Python): env steps/s at N = 1024 for
//! 1 and 2 threads. `cargo run --release --example batch_scaling`
use scara_fault::{Actions, Autoreset, BatchEnv, Buffers, EnvConfig, ResetFaults, TERMS_DIM};
use std::time::Instant;

fn main() {
    let n = 1024;
    let cfg = EnvConfig::default();
    let d = cfg.role.obs_dim();
    for threads in [1, 2, 1, 2] {
        let mut b = BatchEnv::new(cfg, n, threads, 500, Autoreset::NextStep).unwrap();
        let (mut obs, mut rew, mut term, mut trunc) = (vec![0.0; n * d], vec![0.0; n], vec![false; n], vec![false; n]);
        let (mut terms, mut reset, mut fin) = (vec![0.0; n * TERMS_DIM], vec![false; n], vec![0.0; n * d]);
        let seeds: Vec<u64> = (0..n as u64).collect();
        b.reset(Some(&seeds), None, ResetFaults::Sample, None, &mut obs).unwrap();
        let acts = vec![0i64; n];
        let mut run = |steps: usize| {
            let t = Instant::now();
            for _ in 0..steps {
                let bufs = Buffers {
                    obs: &mut obs,
                    reward: &mut rew,
                    terminated: &mut term,
                    truncated: &mut trunc,
                    terms: &mut terms,
                    reset: &mut reset,
                    final_obs: &mut fin,
                    truth: None,
                };
                b.step(Actions::Engage(&acts), bufs).unwrap();
            }
            t.elapsed().as_secs_f64()
        };
        run(20);
        let dt = run(300);
        println!("threads={threads}: {:.0} env steps/s", 300.0 * n as f64 / dt);
    }
}
