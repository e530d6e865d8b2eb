//! Thread scaling of the batched kernel (no Python): env steps/s at N = 64, 1024 and
//! 16384 for the pool on 1 and 2 threads, against this machine's ceiling for two
//! threads at that moment (two independent serial batches of N/2 envs on two plain
//! threads, no pool, no shared data). The three are measured alternately, best of 5,
//! because a VM's speed drifts within seconds; 2 vs 1 threads also as the mean over
//! the 5 runs (the time all of them took), which counts the slow steps a best run
//! leaves out (a chunk stranded by a worker that lost its core on a busy machine).
//! `cargo run --release --example batch_scaling [-- N [STEPS]]` (run it next to a
//! competing process, e.g. `yes > /dev/null &`, to see the busy-machine case; without
//! N it measures N = 64, 1024 and 16384, with (200000 / N) steps per run, 10-2000).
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
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().expect("N and STEPS are integers")).collect();
    let sizes = args.first().map_or(vec![64, 1024, 16384], |&n| vec![n]);
    for n in sizes {
        let steps = args.get(1).copied().unwrap_or((200_000 / n).clamp(10, 2000));
        let (mut one, mut two) = (batch(n, 1, 0), batch(n, 2, 0));
        let mut halves = [batch(n / 2, 1, 0), batch(n / 2, 1, n as u64 / 2)];
        let mut best = [0.0f64; 3];
        let mut seconds = [0.0f64; 2];
        for _ in 0..5 {
            for (i, b) in [&mut one, &mut two].into_iter().enumerate() {
                let rate = run(b, steps);
                best[i] = best[i].max(rate);
                seconds[i] += (steps * n) as f64 / rate;
            }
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
            "N={n:6}: 1 thread {one:7.0} env steps/s, 2 threads {two:7.0} ({:.2}x; mean of the runs {:.2}x), \
             two independent halves {ceiling:7.0} ({:.2}x, the ceiling)",
            two / one,
            seconds[0] / seconds[1],
            ceiling / one
        );
    }
}
