"""``make bench``: scara-fault throughput against anchors measured in the same run.

Prints (and writes to ``out/bench.md``) ratios, not absolute times alone:
1. kernel physics steps/s on one thread (plant alone; plant + faults + observer +
   controller) against MuJoCo's ``mj_step`` (RK4, same dt) on an MJCF of the same arm,
   whose mass matrix and bias forces are checked against the kernel first;
2. a single ``env.step`` through ``gymnasium.make`` against CartPole-v1's;
3. the native vector env at N = 1, 64, 1024, 16384 against ``SyncVectorEnv`` of the
   single env, and 2 threads against 1;
4. peak memory per sub-env at N = 100000.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import scara_fault
from scara_fault import _core

sys.path.insert(0, str(Path(__file__).parent))
from scara_mjcf import check_against_kernel, scara_mjcf  # noqa: E402

FRAME_SKIP = 10


def timed(fn, min_seconds: float) -> float:
    """Run ``fn(k)`` for growing k until it takes ``min_seconds``; return calls per second."""
    k = 1
    while True:
        t0 = time.perf_counter()
        fn(k)
        dt = time.perf_counter() - t0
        if dt >= min_seconds:
            return k / dt
        k = max(k * 2, int(k * min_seconds / max(dt, 1e-6) * 1.1))


def best_of(fn, repeats: int) -> float:
    return max(fn() for _ in range(repeats))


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

    return {
        "mj_step_python_loop": best_of(lambda: timed(py_loop, seconds), repeats),
        "mj_step_rollout": best_of(lambda: timed(rollout, seconds), repeats),
        "mjcf_check_error": err,
        "mujoco_version": mujoco.__version__,
    }


def kernel_rates(steps: int, repeats: int) -> dict[str, float]:
    return {
        k: best_of(lambda k=k: _core.bench_physics(k, steps), repeats) for k in ("plant", "detecting", "accommodating")
    }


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


def vector_rate(n: int, seconds: float, *, native: bool, threads: int | None = None) -> float:
    if native:
        venv = gym.make_vec("ScaraFault-v0", num_envs=n, num_threads=threads)
    else:
        venv = gym.make_vec("ScaraFault-v0", num_envs=n, vectorization_mode="sync")
    venv.reset(seed=0)
    actions = np.zeros(n, dtype=np.int64)

    def run(k):
        for _ in range(k):
            venv.step(actions)

    rate = timed(run, seconds) * n
    venv.close()
    return rate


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
    rows: list[tuple[str, str, str]] = []
    res: dict[str, object] = {"python": platform.python_version(), "scara_fault": scara_fault.__version__}

    mj = mujoco_rates(sec, reps)
    kr = kernel_rates(200_000 if args.quick else 3_000_000, reps)
    res["mujoco"], res["kernel"] = mj, kr
    anchor = mj["mj_step_rollout"]
    rows.append(("MuJoCo mj_step RK4 (C rollout), physics steps/s", f"{anchor:.3g}", "1.0x (anchor)"))
    rows.append(
        (
            "MuJoCo mj_step RK4 (Python loop), physics steps/s",
            f"{mj['mj_step_python_loop']:.3g}",
            f"{mj['mj_step_python_loop'] / anchor:.2f}x",
        )
    )
    for k, label in (
        ("plant", "plant alone"),
        ("detecting", "plant + faults + observer + controller, detecting"),
        ("accommodating", "same, accommodation engaged"),
    ):
        rows.append((f"kernel {label}, physics steps/s, 1 thread", f"{kr[k]:.3g}", f"{kr[k] / anchor:.1f}x MuJoCo"))

    cart = single_env_rate("CartPole-v1", sec)
    scara = single_env_rate("ScaraFault-v0", sec)
    res["single"] = {"cartpole": cart, "scara": scara}
    rows.append(("CartPole-v1 env.step via gymnasium.make, steps/s", f"{cart:.3g}", "1.0x (anchor)"))
    rows.append(
        (
            f"ScaraFault-v0 env.step ({FRAME_SKIP} physics steps), steps/s",
            f"{scara:.3g}",
            f"{scara / cart:.2f}x CartPole (cost {cart / scara:.2f}x)",
        )
    )

    vec: dict[str, float] = {}
    for n in sizes:
        nat = vector_rate(n, sec, native=True)
        syn = vector_rate(n, sec if n <= 1024 else max(sec, 1.0), native=False)
        vec[f"native_{n}"], vec[f"sync_{n}"] = nat, syn
        rows.append(
            (f"vector env N={n}, env steps/s (SyncVectorEnv)", f"{nat:.3g} ({syn:.3g})", f"{nat / syn:.1f}x Sync")
        )
    for n in sizes[1:]:
        one = vector_rate(n, sec, native=True, threads=1)
        two = vector_rate(n, sec, native=True, threads=2)
        vec[f"threads1_{n}"], vec[f"threads2_{n}"] = one, two
        rows.append((f"vector env N={n}, 2 threads vs 1", f"{two:.3g} vs {one:.3g}", f"{two / one:.2f}x"))
        per_thread = one * FRAME_SKIP / kr["detecting"]
        rows.append(
            (
                f"vector env N={n}, 1 thread, physics steps/s vs kernel",
                f"{one * FRAME_SKIP:.3g}",
                f"{per_thread:.0%} of kernel",
            )
        )
    # The same on a busy machine: one competing CPU-bound process on the cores.
    with busy_cpu():
        for n in sizes[1:]:
            one = vector_rate(n, sec, native=True, threads=1)
            two = vector_rate(n, sec, native=True, threads=2)
            vec[f"loaded_threads1_{n}"], vec[f"loaded_threads2_{n}"] = one, two
            rows.append(
                (
                    f"vector env N={n}, 2 threads vs 1, with a competing CPU-bound process",
                    f"{two:.3g} vs {one:.3g}",
                    f"{two / one:.2f}x",
                )
            )
    res["vector"] = vec

    mem = memory_per_env(mem_n)
    res["memory_per_env_bytes"] = mem
    rows.append((f"peak memory per sub-env at N={mem_n}", f"{mem:.0f} B", f"Env struct {_core.ENV_SIZE_BYTES} B"))

    width = max(len(r[0]) for r in rows)
    lines = [f"| {'measurement'.ljust(width)} | value | ratio |", f"|{'-' * (width + 2)}|---|---|"]
    lines += [f"| {a.ljust(width)} | {b} | {c} |" for a, b, c in rows]
    table = "\n".join(lines)
    print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.md").write_text(table + "\n")
    (args.out / "bench.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nwrote {args.out / 'bench.md'} and bench.json (bench process peak RSS {peak:.0f} MiB)")


if __name__ == "__main__":
    main()
