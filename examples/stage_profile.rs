//! Where a kernel physics step's time goes, stage by stage (no Python):
//! `cargo run --release --example stage_profile -- [detecting|accommodating] [steps]
//! [lanes]`; prints ns per physics step of each stage (the fastest of 3 runs) and the
//! same workload's step with and without the counter; with `lanes`, four sims at a time
//! as the vector env steps them (ns per sub-env physics step).
use scara_fault::bench::{stage_profile, BenchKind};
use scara_fault::profile::STAGES;

fn main() -> Result<(), scara_fault::Error> {
    let args: Vec<String> = std::env::args().collect();
    let kind = BenchKind::from_name(args.get(1).map_or("detecting", String::as_str))?;
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2_000_000);
    let lanes = args.get(3).is_some_and(|a| a == "lanes");
    let mut best = stage_profile(kind, steps, lanes)?;
    for _ in 0..2 {
        let r = stage_profile(kind, steps, lanes)?;
        if r.unprofiled_ns < best.unprofiled_ns {
            best = r;
        }
    }
    let sum: f64 = best.stages.iter().map(|s| s.ns_per_step).sum();
    for (s, (_, what)) in best.stages.iter().zip(STAGES) {
        println!("{:>12}  {:6.1} ns  {:4.1} %  {what}", s.name, s.ns_per_step, 100.0 * s.ns_per_step / sum);
    }
    println!("{:>12}  {sum:6.1} ns", "all stages");
    println!("{:>12}  {:6.1} ns  (the same workload, no counter)", "unprofiled", best.unprofiled_ns);
    println!("{:>12}  {:6.1} ns  (with the counter)", "profiled", best.profiled_ns);
    Ok(())
}
