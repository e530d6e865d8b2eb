"""``make bench``: scara-fault throughput against anchors measured in the same run.

Prints (and writes to ``out/bench.md``) ratios, not absolute times alone, each by wall
time and by CPU time of this process (all its threads):
1. kernel physics steps/s and ns per step on one thread (plant alone; plant + faults +
   observer + controller, detecting and accommodating; one ``Env`` stepped in Rust, the
   vector env's workload) against MuJoCo's ``mj_step`` (RK4, same dt) on an MJCF of the
   same arm, whose mass matrix and bias forces are checked against the kernel first;
2. a single ``env.step`` through ``gymnasium.make`` against CartPole-v1's;
3. the native vector env at N = 1, 64, 1024, 16384 against ``SyncVectorEnv`` of the
   single env, against the kernel's own ``Env`` loop, and 2 threads against 1, on an
   idle machine and with a competing CPU-bound process;
4. batched anchors with 2 threads at N = 1024: MuJoCo's ``rollout.Rollout`` of the same
   arm, and EnvPool's MuJoCo ``Reacher-v5`` (when EnvPool is installed);
5. whole episodes in the kernel (``rollout_batch`` of the analytic FTC through
   ``CoreBatch.rollout``): 2 threads vs 1, idle and loaded, and against the Python step
   loop; a study's episodes/s (a 5000-episode cut of ``mass_mismatch``, both policies); the share of a
   standard-suite benchmark run spent in its bootstrap;
6. peak memory per sub-env at N = 100000;
7. where a kernel physics step's time goes, stage by stage (``_core.bench_stages``),
   detecting and accommodating, and detecting with four sims in lanes as the vector env
   steps them, in a second table.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import scara_fault
from scara_fault import _core

sys.path.insert(0, str(Path(__file__).parent))
from scara_mjcf import check_against_kernel, scara_mjcf  # noqa: E402

FRAME_SKIP = 10


class Rate(float):
    """Calls per second of wall time, with ``.cpu``: calls per second of this process's
    CPU time (all threads), so that spinning or descheduled threads show."""

    cpu: float

    def __new__(cls, wall: float, cpu: float) -> Rate:
        r = super().__new__(cls, wall)
        r.cpu = cpu
        return r


def timed(fn, min_seconds: float) -> Rate:
    """Run ``fn(k)`` for growing k until it takes ``min_seconds``; return calls per second."""
    k = 1
    while True:
        t0, c0 = time.perf_counter(), time.process_time()
        fn(k)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if dt >= min_seconds:
            return Rate(k / dt, k / max(dc, 1e-9))
        k = max(k * 2, int(k * min_seconds / max(dt, 1e-6) * 1.1))


def best_of(fn, repeats: int) -> Rate:
    return max((fn() for _ in range(repeats)), key=float)


def mujoco_rates(seconds: float, repeats: int) -> dict[str, float]:
    import mujoco
    import mujoco.rollout

    model = mujoco.MjModel.from_xml_string(scara_mjcf())
    data = mujoco.MjData(model)
    err = check_against_kernel(model, data)
    if err > 1e-6:
        raise SystemExit(f"MJCF disagrees with the kernel's dynamics (relative error {err:.2e})")
    data.qpos[:] = [0.1, 0.5, 0.3]
    data.qvel[:] = [0.5, -0.3, 0.0]
    data.ctrl[:] = [0.5, -0.2, -4.9]

    def py_loop(k):
        for _ in range(k):
            mujoco.mj_step(model, data)

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    ctrl = np.tile(data.ctrl, (1, 1))

    def rollout(k):
        mujoco.rollout.rollout(model, data, state, np.repeat(ctrl[:, None, :], k, axis=1), nstep=k)

    # Batched: nbatch rollouts of the same arm on a pool of threads (10 steps each call,
    # as an env step of the kernel's vector env is 10 physics steps).
    nbatch = 1024
    models = [model] * nbatch  # skip_checks wants the per-rollout list
    datas = [mujoco.MjData(model) for _ in range(2)]
    states = np.repeat(state[None, :], nbatch, axis=0)
    ctrls = np.repeat(ctrl[None, :, :], nbatch, axis=0).repeat(FRAME_SKIP, axis=1)
    out = np.empty((nbatch, FRAME_SKIP, state.size))
    with mujoco.rollout.Rollout(nthread=2) as pool:

        def batched(k):
            for _ in range(k):
                pool.rollout(models, datas, states, ctrls, nstep=FRAME_SKIP, state=out, skip_checks=True)

        batched_rate = best_of(lambda: timed(batched, seconds), repeats)
    return {
        "mj_step_python_loop": best_of(lambda: timed(py_loop, seconds), repeats),
        "mj_step_rollout": best_of(lambda: timed(rollout, seconds), repeats),
        "rollout_2_threads_1024": Rate(batched_rate * nbatch * FRAME_SKIP, batched_rate.cpu * nbatch * FRAME_SKIP),
        "mjcf_check_error": err,
        "mujoco_version": mujoco.__version__,
    }


def kernel_rates(steps: int, repeats: int) -> dict[str, Rate]:
    def one(kind: str) -> Rate:
        c0 = time.process_time()
        wall = _core.bench_physics(kind, steps)
        return Rate(wall, steps / max(time.process_time() - c0, 1e-9))

    return {k: best_of(lambda k=k: one(k), repeats) for k in ("plant", "detecting", "accommodating", "env")}


STAGE_RUNS = {
    "detecting": ("detecting", False),
    "accommodating": ("accommodating", False),
    "detecting_lanes": ("detecting", True),
}


def stage_profiles(steps: int, repeats: int) -> dict[str, tuple[list[tuple[str, str, float]], float, float]]:
    """Per run of ``STAGE_RUNS``, the stage profile of the repeat whose unprofiled step was fastest."""
    return {
        name: min((_core.bench_stages(kind, steps, lanes) for _ in range(repeats)), key=lambda r: r[1])
        for name, (kind, lanes) in STAGE_RUNS.items()
    }


def stage_table(prof: dict[str, tuple[list[tuple[str, str, float]], float, float]], kr: dict[str, Rate]) -> str:
    """Markdown: ns per physics step and share of each stage, the runs side by side."""
    runs = [prof[name] for name in STAGE_RUNS]
    totals = [sum(x[2] for x in stages) for stages, _, _ in runs]
    lines = [
        "| stage | what it holds | detecting, ns/step (share) | accommodating, ns/step (share) "
        "| detecting, 4 sims in lanes, ns per sub-env step (share) |",
        "|---|---|---|---|---|",
    ]
    for i, (name, what, _) in enumerate(runs[0][0]):
        cells = " | ".join(f"{r[0][i][2]:.0f} ({r[0][i][2] / t:.0%})" for r, t in zip(runs, totals, strict=True))
        lines.append(f"| {name} | {what} | {cells} |")
    lines += [
        "| all stages | the stages' sum | " + " | ".join(f"{t:.0f}" for t in totals) + " |",
        "| unprofiled | the same workload without the counter | " + " | ".join(f"{r[1]:.0f}" for r in runs) + " |",
        "| profiled | with it (the difference is taken off the stages, equally) | "
        + " | ".join(f"{r[2]:.0f}" for r in runs)
        + " |",
        f"| plant alone | RK4 of the rigid arm, no friction or faults (above) | {1e9 / kr['plant']:.0f} | - | - |",
    ]
    return "\n".join(lines)


def envpool_rate(n: int, threads: int, seconds: float) -> Rate | None:
    """EnvPool's MuJoCo Reacher-v5, N envs stepped synchronously on ``threads`` threads."""
    try:
        import envpool
    except ImportError:
        return None
    env = envpool.make("Reacher-v5", env_type="gymnasium", num_envs=n, batch_size=n, num_threads=threads, seed=0)
    env.reset()
    return batched_rate(env, np.zeros((n, *env.action_space.shape), dtype=np.float32), n, seconds)


def batched_rate(env, actions: np.ndarray, n: int, seconds: float) -> Rate:
    """Env steps/s (over all ``n`` sub-envs) of a batched env stepped with ``actions``; closes it."""

    def run(k):
        for _ in range(k):
            env.step(actions)

    rate = timed(run, seconds)
    env.close()
    return Rate(rate * n, rate.cpu * n)


def study_rate(episodes: int) -> float:
    """Episodes/s of a cut of the packaged ``mass_mismatch`` study (both policies)."""
    from scara_fault.study import load_spec, packaged_specs, run_study

    text = packaged_specs()["mass_mismatch"].read_text()
    cut = text.replace("episodes = 100000", f"episodes = {episodes}").replace(
        "chunk_size = 5000", f"chunk_size = {episodes}"
    )
    if f"episodes = {episodes}\n" not in cut:
        raise SystemExit(
            "benchmarks/bench.py: the mass_mismatch spec no longer says 'episodes = 100000'; update study_rate"
        )
    with tempfile.TemporaryDirectory() as d:
        spec_path = Path(d) / "spec.toml"
        spec_path.write_text(cut)
        t0 = time.perf_counter()
        run_study(load_spec(spec_path), Path(d) / "out", progress=False)
        return episodes / (time.perf_counter() - t0)


def benchmark_statistics_share(suite: str) -> dict[str, float]:
    """The share of a benchmark run (the baselines on ``suite``, tables only, as
    ``scara-fault benchmark --no-plots``) spent in its statistics (``summarize``: the
    bootstrap CIs of every row)."""
    from scara_fault import benchmark

    spent = [0.0]
    inner = benchmark.summarize

    def timed_summarize(*a, **k):
        t = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            spent[0] += time.perf_counter() - t

    benchmark.summarize = timed_summarize
    try:
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            benchmark.run_benchmark(suites=(suite,), out=d, plots=False)
            total = time.perf_counter() - t0
    finally:
        benchmark.summarize = inner
    return {"seconds": total, "statistics_seconds": spent[0], "share": spent[0] / total}


def rollout_rates(n: int, repeats: int, loaded_too: bool = True) -> dict[str, Rate]:
    """Episodes/s of ``rollout_batch`` of the analytic FTC over ``n`` episodes of the
    ``mass_mismatch`` study (500 steps each, its faults and plants): in the kernel
    (``CoreBatch.rollout``) on 1 and 2 threads, alternately ``repeats`` times (best of
    each), idle and next to a CPU-bound process, and through the Python step loop on 2
    threads (the same numbers: a test compares them)."""
    from scara_fault.policies import AnalyticFTC
    from scara_fault.rollout import rollout_batch
    from scara_fault.study import load_spec, packaged_specs, sample_episode
    from scara_fault.vector import ScaraFaultVectorEnv

    spec = load_spec(packaged_specs()["mass_mismatch"])
    eps = [sample_episode(spec, i) for i in range(n)]
    seeds = [e["row"]["episode_seed"] for e in eps]
    faults = [e["faults"] for e in eps]
    configs = [e["env"] for e in eps]
    steps = spec.study["max_episode_steps"]

    def rate(threads: int, native: bool = True) -> Rate:
        env = ScaraFaultVectorEnv(
            num_envs=n, ground_truth=True, autoreset_mode="disabled", max_episode_steps=steps, num_threads=threads
        )
        pol = AnalyticFTC(env)
        t0, c0 = time.perf_counter(), time.process_time()
        rollout_batch(env, pol, "analytic", seeds, faults, steps, configs=configs, native=native)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        env.close()
        return Rate(n / dt, n / max(dc, 1e-9))

    def one_two() -> tuple[Rate, Rate]:
        ones, twos = [], []
        for _ in range(repeats):
            ones.append(rate(1))
            twos.append(rate(2))
        return max(ones, key=float), max(twos, key=float)

    out: dict[str, Rate] = {}
    out["threads1"], out["threads2"] = one_two()
    out["python_loop_threads2"] = max((rate(2, native=False) for _ in range(max(1, repeats // 2))), key=float)
    if loaded_too:
        with busy_cpu():
            out["loaded_threads1"], out["loaded_threads2"] = one_two()
    return out


def single_env_rate(env_id: str, seconds: float, **kwargs) -> float:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(64)]

    def run(k):
        for i in range(k):
            _, _, term, trunc, _ = env.step(actions[i % 64])
            if term or trunc:
                env.reset()

    return timed(run, seconds)


def vector_rate(n: int, seconds: float, *, native: bool, threads: int | None = None) -> Rate:
    if native:
        venv = gym.make_vec("ScaraFault-v0", num_envs=n, num_threads=threads)
    else:
        venv = gym.make_vec("ScaraFault-v0", num_envs=n, vectorization_mode="sync")
    venv.reset(seed=0)
    return batched_rate(venv, np.zeros(n, dtype=np.int64), n, seconds)


def threads_1_2(n: int, seconds: float, repeats: int) -> tuple[Rate, Rate]:
    """1 and 2 threads at N = n, measured alternately ``repeats`` times (best of each):
    this VM's speed drifts by tens of percent within seconds, so back-to-back single
    measurements compare two different machines."""
    ones, twos = [], []
    for _ in range(repeats):
        ones.append(vector_rate(n, seconds, native=True, threads=1))
        twos.append(vector_rate(n, seconds, native=True, threads=2))
    return max(ones, key=float), max(twos, key=float)


SCALING_PROBE = "import sys; from scara_fault import _core; print(_core.bench_physics('env', int(sys.argv[1])))"


def process_scaling(steps: int, repeats: int) -> dict[str, float]:
    """Physics steps/s of one process running the kernel's Env loop, and the sum over two
    such processes at once, alternately ``repeats`` times (best of each)."""

    def run(k: int) -> float:
        procs = [
            subprocess.Popen([sys.executable, "-c", SCALING_PROBE, str(steps)], stdout=subprocess.PIPE, text=True)
            for _ in range(k)
        ]
        return sum(float(p.communicate()[0]) for p in procs)

    one = two = 0.0
    for _ in range(repeats):
        one, two = max(one, run(1)), max(two, run(2))
    return {"one": one, "two": two}


MEMORY_PROBE = r"""
import sys, numpy as np, scara_fault

def status(key):
    # VmHWM is this process's own peak RSS (ru_maxrss would inherit the parent's across exec).
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

n = int(sys.argv[1])
before = status("VmRSS")
venv = scara_fault.ScaraFaultVectorEnv(num_envs=n)
venv.reset(seed=0)
venv.step(np.zeros(n, dtype=np.int64))
print((status("VmHWM") - before) / n)
"""


class busy_cpu:
    """A competing CPU-bound process for the duration of a ``with`` block."""

    def __enter__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.2)

    def __exit__(self, *exc: object) -> None:
        self.proc.kill()
        self.proc.wait()


def memory_per_env(n: int) -> float:
    out = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(n)], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("out"))
    parser.add_argument("--seconds", type=float, default=1.0, help="minimum time per measurement")
    parser.add_argument("--repeats", type=int, default=3, help="best of this many (kernel and MuJoCo)")
    parser.add_argument("--quick", action="store_true", help="short smoke run (small N, short times)")
    args = parser.parse_args()
    sec = 0.1 if args.quick else args.seconds
    reps = 1 if args.quick else args.repeats
    sizes = [1, 64] if args.quick else [1, 64, 1024, 16384]
    mem_n = 1000 if args.quick else 100_000
    rows: list[tuple[str, str, str, str]] = []
    res: dict[str, object] = {"python": platform.python_version(), "scara_fault": scara_fault.__version__}

    def row(label: str, value: str, a: Rate, b: Rate, unit: str) -> None:
        """A row with the ratio a / b by wall time and by CPU time."""
        rows.append((label, value, f"{a / b:.2f}x {unit}", f"{a.cpu / b.cpu:.2f}x"))

    mj = mujoco_rates(sec, reps)
    kr = kernel_rates(200_000 if args.quick else 3_000_000, reps)
    res["mujoco"], res["kernel"] = mj, kr
    anchor = mj["mj_step_rollout"]
    rows.append(("MuJoCo mj_step RK4 (C rollout), physics steps/s", f"{anchor:.3g}", "1.0x (anchor)", "1.0x"))
    row(
        "MuJoCo mj_step RK4 (Python loop), physics steps/s",
        f"{mj['mj_step_python_loop']:.3g}",
        mj["mj_step_python_loop"],
        anchor,
        "",
    )
    for k, label in (
        ("plant", "plant alone"),
        ("detecting", "plant + faults + observer + controller, detecting"),
        ("accommodating", "same, accommodation engaged"),
        ("env", "one Env stepped in Rust (the vector env's workload)"),
    ):
        row(
            f"kernel {label}, physics steps/s (ns/step), 1 thread",
            f"{kr[k]:.3g} ({1e9 / kr[k]:.0f} ns)",
            kr[k],
            anchor,
            "MuJoCo",
        )

    cart = single_env_rate("CartPole-v1", sec)
    scara = single_env_rate("ScaraFault-v0", sec)
    res["single"] = {"cartpole": cart, "scara": scara}
    rows.append(("CartPole-v1 env.step via gymnasium.make, steps/s", f"{cart:.3g}", "1.0x (anchor)", "1.0x"))
    row(f"ScaraFault-v0 env.step ({FRAME_SKIP} physics steps), steps/s", f"{scara:.3g}", scara, cart, "CartPole")

    vec: dict[str, float] = {}
    for n in sizes:
        nat = vector_rate(n, sec, native=True)
        syn = vector_rate(n, sec if n <= 1024 else max(sec, 1.0), native=False)
        vec[f"native_{n}"], vec[f"sync_{n}"] = nat, syn
        row(f"vector env N={n}, env steps/s (SyncVectorEnv)", f"{nat:.3g} ({syn:.3g})", nat, syn, "Sync")
    kernel_env = Rate(kr["env"] / FRAME_SKIP, kr["env"].cpu / FRAME_SKIP)
    # The machine's own ceiling for two cores: two independent processes running the
    # kernel's Env loop against one (a VM's vCPUs may share a physical core or a host).
    ceiling = process_scaling(200_000 if args.quick else 2_000_000, reps)
    res["two_processes_vs_one"] = ceiling
    rows.append(
        (
            "two kernel processes vs one (this machine's 2-core ceiling), physics steps/s",
            f"{ceiling['two']:.3g} vs {ceiling['one']:.3g}",
            f"{ceiling['two'] / ceiling['one']:.2f}x",
            "-",
        )
    )
    for n in sizes[1:]:
        one, two = threads_1_2(n, sec, reps)
        vec[f"threads1_{n}"], vec[f"threads2_{n}"] = one, two
        row(f"vector env N={n}, 2 threads vs 1", f"{two:.3g} vs {one:.3g}", two, one, "")
        row(
            f"vector env N={n}, 1 thread vs the kernel's Env loop, env steps/s",
            f"{one:.3g} vs {kernel_env:.3g}",
            one,
            kernel_env,
            "kernel",
        )
    # The same on a busy machine: one competing CPU-bound process on the cores.
    with busy_cpu():
        for n in sizes[1:]:
            one, two = threads_1_2(n, sec, reps)
            vec[f"loaded_threads1_{n}"], vec[f"loaded_threads2_{n}"] = one, two
            row(
                f"vector env N={n}, 2 threads vs 1, with a competing CPU-bound process",
                f"{two:.3g} vs {one:.3g}",
                two,
                one,
                "",
            )
    res["vector"] = vec

    # Batched anchors, 2 threads, N = 1024.
    n = 1024 if not args.quick else 64
    ours = vector_rate(n, sec, native=True, threads=2)
    ours_physics = Rate(ours * FRAME_SKIP, ours.cpu * FRAME_SKIP)
    mjb = mj["rollout_2_threads_1024"]
    row(
        f"vector env N={n} vs MuJoCo rollout.Rollout (2 threads, N=1024), physics steps/s",
        f"{ours_physics:.3g} vs {mjb:.3g}",
        ours_physics,
        mjb,
        "MuJoCo",
    )
    ep = envpool_rate(n, 2, sec)
    res["batched"] = {"ours_env_steps": ours, "mujoco_rollout_physics_steps": mjb, "envpool_reacher": ep}
    if ep is None:
        rows.append(("EnvPool Reacher-v5 (2 threads), env steps/s", "EnvPool not installed", "-", "-"))
    else:
        row(
            f"vector env N={n} vs EnvPool MuJoCo Reacher-v5 (2 threads, N={n}), env steps/s",
            f"{ours:.3g} vs {ep:.3g}",
            ours,
            ep,
            "EnvPool",
        )

    # Whole episodes in the kernel (the studies' and the benchmark's baselines).
    ro_n = 32 if args.quick else 256
    ro = rollout_rates(ro_n, reps)
    res["rollout"] = ro
    row(
        f"rollout in the kernel, analytic FTC, {ro_n} study episodes, 2 threads vs 1, episodes/s",
        f"{ro['threads2']:.1f} vs {ro['threads1']:.1f}",
        ro["threads2"],
        ro["threads1"],
        "",
    )
    row(
        "same, with a competing CPU-bound process",
        f"{ro['loaded_threads2']:.1f} vs {ro['loaded_threads1']:.1f}",
        ro["loaded_threads2"],
        ro["loaded_threads1"],
        "",
    )
    row(
        "same, 2 threads, in the kernel vs the Python step loop (vector env), episodes/s",
        f"{ro['threads2']:.1f} vs {ro['python_loop_threads2']:.1f}",
        ro["threads2"],
        ro["python_loop_threads2"],
        "loop",
    )

    study_eps = 200 if args.quick else 5000
    st = study_rate(study_eps)
    res["study_episodes_per_s"] = st
    rows.append((f"study: {study_eps} episodes of mass_mismatch, both policies, episodes/s", f"{st:.1f}", "-", "-"))
    share = benchmark_statistics_share("paper" if args.quick else "standard")
    res["benchmark_statistics_share"] = share
    rows.append(
        (
            "standard-suite benchmark of the baselines (tables only): share of its run in the bootstrap",
            f"{100 * share['share']:.1f} % of {share['seconds']:.1f} s",
            "-",
            "-",
        )
    )

    mem = memory_per_env(mem_n)
    res["memory_per_env_bytes"] = mem
    rows.append((f"peak memory per sub-env at N={mem_n}", f"{mem:.0f} B", f"Env struct {_core.ENV_SIZE_BYTES} B", "-"))

    prof = stage_profiles(200_000 if args.quick else 2_000_000, reps)
    res["stages"] = {
        k: {name: ns for name, _, ns in v[0]} | {"unprofiled": v[1], "profiled": v[2]} for k, v in prof.items()
    }
    stages = stage_table(prof, kr)

    width = max(len(r[0]) for r in rows)
    lines = [f"| {'measurement'.ljust(width)} | value | ratio (wall time) | ratio (CPU time) |"]
    lines.append(f"|{'-' * (width + 2)}|---|---|---|")
    lines += [f"| {a.ljust(width)} | {b} | {c} | {d} |" for a, b, c, d in rows]
    table = (
        "\n".join(lines) + "\n\nWhere a kernel physics step's time goes (1 thread, `_core.bench_stages`):\n\n" + stages
    )
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.md").write_text(table + "\n")
    (args.out / "bench.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nwrote {args.out / 'bench.md'} and bench.json (bench process peak RSS {peak:.0f} MiB)")


if __name__ == "__main__":
    main()
