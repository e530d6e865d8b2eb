//! Cost of one physics step of the kernel (no Python): `cargo run --release --example
//! step_rate -- [detecting|accommodating|plant] [steps]`; prints ns per step (best of 5
//! runs of `make bench`'s workload, `scara_fault::bench::physics_steps_per_second`).
use scara_fault::bench::{physics_steps_per_second, BenchKind};

fn main() -> Result<(), scara_fault::Error> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("detecting", String::as_str);
    let kind = BenchKind::from_name(name)?;
    let steps: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2_000_000);
    let best = (0..5).map(|_| physics_steps_per_second(kind, steps)).fold(0.0, f64::max);
    println!("{name}: {:.1} ns per physics step", 1e9 / best);
    Ok(())
}
