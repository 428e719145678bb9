"""IQL gradient-step throughput: a straightforward PyTorch IQL (CORL-like) vs ``sb3_pref.IQL``.

Batch 256, obs 39, act 4 (MetaWorld sizes), float32 on the CPU, batch sampling included. Times, in
interleaved blocks, the straightforward update, ``sb3_pref.IQL`` (its hand-written fused update) and, with
``--autograd``, ``sb3_pref.IQL`` on its autograd path (``fused_update = False``; ``--compile`` also that path
under ``torch.compile``) and, with ``--d3rlpy-python``, d3rlpy 2.8.1's IQL (``d3rlpy_worker.py``, run by that
interpreter: d3rlpy pins gymnasium 1.0, so it needs a venv of its own). Prints ms per gradient step, the compute
floor (FLOPs per step / sgemm rate measured in this run), the median ratio to the straightforward update over the
blocks, and the load average.

    python benchmarks/speed/iql_throughput.py [--threads 2] [--steps 300] [--repeats 5] [--autograd] [--compile]
    python -m venv /tmp/d3 && /tmp/d3/bin/pip install torch==2.13.0 d3rlpy==2.8.1
    python benchmarks/speed/iql_throughput.py --precision fp32 --d3rlpy-python /tmp/d3/bin/python

Every block's seconds per gradient step go to ``benchmarks/results/speed/iql_throughput.csv`` (``harness.py``).
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Recorder, add_arguments

from sb3_pref.gemm import requested_gemm


def linear_flops(batch: int, dims: list[int], input_grad: bool) -> tuple[int, int]:
    """(forward, backward) FLOPs of an MLP with layer widths ``dims``; backward = weight grads + input grads."""
    fwd = sum(2 * batch * a * b for a, b in itertools.pairwise(dims))
    bwd_in = sum(2 * batch * a * b for i, (a, b) in enumerate(itertools.pairwise(dims)) if i > 0 or input_grad)
    return fwd, fwd + bwd_in


def iql_step_flops(batch: int, obs_dim: int, act_dim: int, hidden: int = 256) -> int:
    """Matmul FLOPs of one IQL update: target twin-Q fwd, V fwd on s and s', V bwd, twin-Q fwd+bwd, actor fwd+bwd."""
    q = [obs_dim + act_dim, hidden, hidden, 1]
    v = [obs_dim, hidden, hidden, 1]
    pi = [obs_dim, hidden, hidden, act_dim]
    q_f, q_b = linear_flops(batch, q, False)
    v_f, v_b = linear_flops(batch, v, False)
    pi_f, pi_b = linear_flops(batch, pi, False)
    return 2 * q_f + 2 * v_f + v_b + 2 * (q_f + q_b) + pi_f + pi_b


def sgemm_rate(n: int = 1024, seconds: float = 1.0, dtype: th.dtype = th.float32) -> float:
    """FLOP/s of a big matmul in ``dtype`` (best of several timed blocks)."""
    a, b = th.randn(n, n, dtype=dtype), th.randn(n, n, dtype=dtype)
    out = th.empty(n, n, dtype=dtype)
    for _ in range(3):
        th.mm(a, b, out=out)
    best = 0.0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        for _ in range(5):
            th.mm(a, b, out=out)
        best = max(best, 5 * 2 * n**3 / (time.perf_counter() - t0))
    return best


def make_data(n: int, obs_dim: int, act_dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        "rewards": rng.uniform(0, 2, n).astype(np.float32),
        "next_observations": rng.standard_normal((n, obs_dim)).astype(np.float32),
        "terminals": (rng.random(n) < 0.01).astype(np.float32),
    }


def time_reference(data: dict[str, np.ndarray], steps: int, batch: int) -> float:
    from sb3_pref.algos.iql.reference import ReferenceIQL

    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    ref = ReferenceIQL(obs_dim, act_dim)
    tensors = {k: th.as_tensor(v) for k, v in data.items()}
    for _ in range(20):
        ref.update(*ref.sample(tensors, batch))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        ref.update(*ref.sample(tensors, batch))
    return (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps


def make_ours(data: dict[str, np.ndarray], batch: int, compile: bool = False, fused: bool = True, precision: str = "fp32"):
    from sb3_pref import IQL

    model = IQL(
        "MlpPolicy", None, dataset=data, batch_size=batch, seed=0, device="cpu", compile=compile, precision=precision
    )
    model.fused_update = fused
    model.learn(20, log_interval=0)
    return model


def time_ours(model, steps: int) -> tuple[float, float]:
    """(wall, process CPU) seconds per gradient step of ``model.learn``."""
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(steps, log_interval=0, reset_num_timesteps=False)
    return (time.perf_counter() - t0) / steps, (time.process_time() - c0) / steps


class D3rlpyWorker:
    """d3rlpy's IQL in its own interpreter (``d3rlpy_worker.py``), asked for N timed gradient steps at a time."""

    def __init__(self, python: str, args) -> None:
        import subprocess

        worker = Path(__file__).resolve().parent / "d3rlpy_worker.py"
        cmd = [python, str(worker), "--threads", str(args.threads), "--batch", str(args.batch),
               "--obs-dim", str(args.obs_dim), "--act-dim", str(args.act_dim)]  # fmt: skip
        env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        ready = self.proc.stdout.readline()
        while ready and not ready.startswith("ready"):  # d3rlpy logs its build to stdout
            ready = self.proc.stdout.readline()
        if not ready:
            raise SystemExit(f"--d3rlpy-python {python}: d3rlpy_worker.py did not start (is d3rlpy installed there?)")
        self.version = ready.split()[2]

    def time(self, steps: int) -> tuple[float, float]:
        self.proc.stdin.write(f"{steps}\n")
        self.proc.stdin.flush()
        wall, cpu = self.proc.stdout.readline().split()
        return float(wall), float(cpu)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=300, help="gradient steps per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks per implementation (best is kept)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--autograd", action="store_true", help="also time sb3_pref.IQL's autograd path (fused_update=False)")
    parser.add_argument(
        "--compile", action="store_true", help="also time the autograd path under torch.compile (about a minute to compile)"
    )
    parser.add_argument(
        "--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"],
        help="precisions of sb3_pref.IQL to time (bf16: hidden-layer matmuls in bf16)",
    )  # fmt: skip
    parser.add_argument(
        "--d3rlpy-python", metavar="PYTHON",
        help="also time d3rlpy's IQL, run by this interpreter (a venv with d3rlpy 2.8.1 and torch)",
    )  # fmt: skip
    add_arguments(parser)
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    th.manual_seed(0)
    np.random.seed(0)
    load_before = os.getloadavg()[0]

    data = make_data(100_000, args.obs_dim, args.act_dim)
    rate = sgemm_rate()
    rate_bf16 = sgemm_rate(dtype=th.bfloat16) if "bf16" in args.precision else None
    flops = iql_step_flops(args.batch, args.obs_dim, args.act_dim)
    floor = flops / rate
    models = {}
    for precision in args.precision:
        suffix = "" if precision == "fp32" else f" {precision}"
        models[f"sb3_pref.IQL{suffix}"] = make_ours(data, args.batch, precision=precision)
        if args.autograd:
            models[f"sb3_pref.IQL (autograd){suffix}"] = make_ours(data, args.batch, fused=False, precision=precision)
    compile_s = 0.0
    if args.compile:
        t0 = time.perf_counter()
        models["sb3_pref.IQL (autograd, compiled)"] = make_ours(data, args.batch, compile=True, fused=False)
        compile_s = time.perf_counter() - t0
    d3rlpy = D3rlpyWorker(args.d3rlpy_python, args) if args.d3rlpy_python else None
    if d3rlpy is not None:
        models[f"d3rlpy {d3rlpy.version} IQL"] = d3rlpy
    ref_times: list[tuple[float, float]] = []
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in models}
    params = {k: getattr(args, k) for k in ("threads", "steps", "repeats", "batch", "obs_dim", "act_dim")}
    params["gemm"] = requested_gemm()  # the route of sb3_pref.IQL's fp32 products (SB3_PREF_GEMM)
    rec = Recorder.from_args("iql_throughput", args, params)
    for block in range(args.repeats):  # interleaved so load from other processes hits all alike
        ref_times.append(time_reference(data, args.steps, args.batch))
        rec.add("straightforward (CORL-like)", ref_times[-1][0], block, 0)
        for position, (name, model) in enumerate(models.items(), start=1):
            times[name].append(model.time(args.steps) if model is d3rlpy else time_ours(model, args.steps))
            rec.add(name, times[name][-1][0], block, position)
    print(rec.header())
    print(
        f"threads {args.threads}, batch {args.batch}, obs {args.obs_dim}, act {args.act_dim}, "
        f"{args.steps} steps x {args.repeats}, load average {load_before:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    print(f"sgemm rate                 {rate / 1e9:8.1f} GFLOP/s")
    print(f"FLOPs per step             {flops / 1e9:8.3f} GFLOP")
    print(f"compute floor              {floor * 1e3:8.2f} ms/step")
    if rate_bf16 is not None:
        print(f"bf16 matmul rate           {rate_bf16 / 1e9:8.1f} GFLOP/s")
        print(f"compute floor, bf16        {flops / rate_bf16 * 1e3:8.2f} ms/step  (every matmul at the big-bf16 rate)")

    def row(name: str, block_times: list[tuple[float, float]], extra: str = "") -> None:
        wall = [t[0] for t in block_times]
        ratio = np.median([t[0] / r[0] for t, r in zip(block_times, ref_times, strict=True)])
        print(
            f"{name:34s}{min(wall) * 1e3:8.2f} ms/step  (median {np.median(wall) * 1e3:.2f}, "
            f"CPU {min(t[1] for t in block_times) * 1e3:.2f})  {min(wall) / floor:5.2f} x floor  "
            f"{ratio:5.2f} x straightforward{extra}"
        )
        if " bf16" in name and name.replace(" bf16", "") in times:
            base = times[name.replace(" bf16", "")]
            speedup = np.median([b[0] / t[0] for t, b in zip(block_times, base, strict=True)])
            print(f"{'':34s}bf16 speed-up over the fp32 step of the same path: {speedup:.2f}x (median over blocks)")

    print("wall ms/step: best of the timed blocks; CPU = process CPU time per step (all threads), best block;")
    print("x straightforward: median over blocks of the ratio to the straightforward block timed just before")
    row("straightforward (CORL-like)", ref_times)
    for name in models:
        row(name, times[name], f"  (compiling took {compile_s:.0f} s)" if "compiled" in name else "")
    if d3rlpy is not None:
        d3_name = f"d3rlpy {d3rlpy.version} IQL"
        for name in models:
            if name != d3_name:
                speedup = np.median([d[0] / t[0] for t, d in zip(times[name], times[d3_name], strict=True)])
                print(f"{name:34s}{speedup:5.2f} x faster than d3rlpy (median over blocks)")
        d3rlpy.close()
    rec.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
