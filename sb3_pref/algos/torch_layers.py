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
