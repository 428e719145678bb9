"""The fused reward step's one-column output layer, alone at the step's shapes: MKL's batched ``bmm`` with one
column (what the step ran before) against one matrix-vector product a member (what it runs now), and the rank-one
input gradient as ``bmm`` against a broadcast product. Then the bf16 autograd reward step (``precision: bf16``,
the readable step under autocast) with its output layer as the one-column product (before) and as a broadcast
product and a sum (``EnsembleMLP.forward`` now). docs/precision.md ("The reward step's output layer").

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


def per_call(fn: Callable[[], object], calls: int = CALLS) -> Callable[[], float]:
    """A harness case: ``calls`` calls of ``fn``, returning the seconds per call."""

    def case() -> float:
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        return (time.perf_counter() - start) / calls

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
    steps = {"one-column": bf16_step("one-column"), "autograd": bf16_step("autograd"), "fused": bf16_step("fused")}
    stats = summarize(run_blocks({k: per_call(v, 20) for k, v in steps.items()}, BLOCKS, warmup=True),
                      baseline="one-column")  # fmt: skip
    t = {k: stats[k]["median"] * 1e3 for k in steps}
    print(f"\nthe bf16 reward step, 3 x MR-linear, 32 pairs x 2 x 25 steps, 43 features, 256 x 256; ms per step "
          f"(median of {BLOCKS} interleaved blocks of 20)")
    print("| autograd, output layer as one-column bmm | autograd, as broadcast product and sum | fused (update: fused) "
          "| autograd / one-column | fused / one-column |")
    print("|---|---|---|---|---|")
    print(f"| {t['one-column']:.2f} | {t['autograd']:.2f} | {t['fused']:.2f} | "
          f"{t['one-column'] / t['autograd']:.2f}x | {t['one-column'] / t['fused']:.2f}x |")


def bf16_step(update: str) -> Callable[[], None]:
    """One bf16 training step of RewardEnsemble: ``"autograd"`` its readable path (gather, autocast forward, loss,
    backward, fused Adam), ``"one-column"`` the same with the output layer as ``in_fp32(layer, x)`` (what
    ``EnsembleMLP.forward`` ran before), ``"fused"`` the hand-written step of reward/fused.py in bf16."""
    from sb3_pref.precision import autocast, in_fp32
    from sb3_pref.reward.fused import FusedRewardStep
    from sb3_pref.reward.networks import EnsembleMLP, output_activation, preference_loss

    class OneColumn(EnsembleMLP):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            for layer in self.layers[:-1]:
                x = torch.relu(layer(x))
            return output_activation(in_fp32(self.layers[-1], x).squeeze(-1), self.kind)

    gen = torch.Generator().manual_seed(0)
    e, b, length, features = MEMBERS, ROWS // 50, 25, 43
    net = (OneColumn if update == "one-column" else EnsembleMLP)(e, features, (HIDDEN, HIDDEN), "linear", gen)
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-4, fused=True)
    feats = torch.randn(20_000, features, generator=gen).to(torch.bfloat16)
    rows = torch.randint(0, 20_000, (e, b, 2, length), generator=gen)
    mu = torch.randint(0, 2, (e, b), generator=gen).float()
    if update == "fused":
        fused = FusedRewardStep(net, length, precision="bf16")

        def fused_step() -> None:
            fused(feats, rows, mu)
            optimizer.step()

        return fused_step

    def step() -> None:
        with autocast("bf16", "cpu"):
            ret = net(feats[rows.reshape(e, -1)]).reshape(e, b, 2, length).sum(-1)
        losses = preference_loss(ret[..., 0], ret[..., 1], mu, "linear")
        optimizer.zero_grad(set_to_none=True)
        losses.mean(1).sum().backward()
        optimizer.step()

    return step


if __name__ == "__main__":
    main()
