"""The fused reward step's one-column output layer, alone at the step's shapes: MKL's batched ``bmm`` with one
column (what the step ran before) against one matrix-vector product a member (what it runs now), and the rank-one
input gradient as ``bmm`` against a broadcast product. docs/precision.md ("The reward step's output layer").

    python benchmarks/speed/output_layer.py --threads 1
    python benchmarks/speed/output_layer.py --threads 2
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import run_blocks, summarize

MEMBERS, ROWS, HIDDEN = 3, 1600, 256  # 3 x MR-linear, 32 pairs x 2 segments x 25 steps, 256 hidden units
CALLS, BLOCKS = 100, 5


def per_call(fn: Callable[[], object]) -> Callable[[], float]:
    """A harness case: ``CALLS`` calls of ``fn``, returning the seconds per call."""

    def case() -> float:
        start = time.perf_counter()
        for _ in range(CALLS):
            fn()
        return (time.perf_counter() - start) / CALLS

    return case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    e, n, h = MEMBERS, ROWS, HIDDEN
    acts, w, bias = (torch.randn(e, n, h, generator=gen), torch.randn(e, h, 1, generator=gen),
                     torch.randn(e, 1, 1, generator=gen))  # fmt: skip
    d_y, y, g, d_h = torch.randn(e, n, 1, generator=gen), torch.empty(e, n, 1), torch.empty(e, h, 1), torch.empty(e, n, h)

    def forward_mv() -> None:
        for k in range(e):
            torch.addmv(bias[k, 0], acts[k], w[k, :, 0], out=y[k, :, 0])

    def w_grad_mv() -> None:
        for k in range(e):
            torch.mv(acts[k].T, d_y[k, :, 0], out=g[k, :, 0])

    rows = [
        ("forward, (1600 x 256) x 256", lambda: torch.baddbmm(bias, acts, w, out=y), forward_mv),
        ("weight gradient, (256 x 1600) x 1600", lambda: torch.bmm(acts.transpose(1, 2), d_y, out=g), w_grad_mv),
        ("rank one, (1600 x 1) x (1 x 256)", lambda: torch.bmm(d_y, w.transpose(1, 2), out=d_h),
         lambda: torch.mul(d_y, w.transpose(1, 2), out=d_h)),
    ]  # fmt: skip
    print(f"{e} members x {n} rows x {h}, {args.threads} thread(s); us per call (median of {BLOCKS} interleaved "
          f"blocks of {CALLS})")
    print("| product | bmm / baddbmm | matrix-vector a member (rank one: broadcast mul) | ratio |")
    print("|---|---|---|---|")
    for name, old, new in rows:
        stats = summarize(run_blocks({"old": per_call(old), "new": per_call(new)}, BLOCKS, warmup=True), baseline="new")
        t_old, t_new = stats["old"]["median"] * 1e6, stats["new"]["median"] * 1e6
        print(f"| {name} | {t_old:,.0f} | {t_new:,.0f} | {t_old / t_new:.1f}x |")


if __name__ == "__main__":
    main()
