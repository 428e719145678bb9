"""Network pieces shared by the algorithms."""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_pref.precision import in_fp32


class MLP(nn.Sequential):
    """An ``nn.Sequential`` MLP; under bf16 autocast its output layer (and what follows it) runs in fp32, so that
    values, action means and scores that feed the losses keep fp32 precision."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        if not th.is_autocast_enabled(x.device.type):
            return super().forward(x)
        last = max(i for i, m in enumerate(self) if isinstance(m, nn.Linear))
        for module in self[:last]:
            x = module(x)
        return in_fp32(self[last:], x)  # autocast is off in there, so the slice runs as a plain Sequential


def _layers(net: nn.Module) -> list[nn.Module]:
    if isinstance(net, nn.Sequential):
        return [m for child in net for m in _layers(child)]
    return [net]


def rowwise_forward(net: nn.Module, x: th.Tensor) -> th.Tensor:
    """``net(x)`` for ``x`` of shape ``(B, in)``, each row computed on its own, so its result does not depend on B.

    ``nn.Linear`` on B rows is one ``(B, in) x (in, out)`` matmul whose kernel (and so the float32 rounding of each
    row) changes with B: a row of a 50-row batch differs from the same row alone by ~1e-7, which a MuJoCo episode
    amplifies. Here each linear layer is one ``baddbmm`` with the rows as its batch, a ``(1, in) x (in, out)``
    product per row whatever B is. A single row is computed as a batch of two copies of it: a ``bmm`` of batch one
    runs as one multi-threaded matmul, which (with the fused layout's strided weights and two threads) rounds
    differently from the per-row products of a larger batch. ``net`` is an ``nn.Sequential`` (nested ones too) of
    ``nn.Linear`` layers and elementwise modules (activations, tanh, dropout in eval mode); other modules are
    applied as they are.
    """
    n = x.shape[0]
    h = (x.repeat(2, 1) if n == 1 else x).unsqueeze(1)
    for module in _layers(net):
        if isinstance(module, nn.Linear):
            weight = module.weight.t().unsqueeze(0).expand(h.shape[0], -1, -1)
            if module.bias is None:
                h = th.bmm(h, weight)
            else:
                h = th.baddbmm(module.bias.view(1, 1, -1).expand(h.shape[0], 1, -1), h, weight)
        else:
            h = module(h)
    return h.squeeze(1)[:n]
