"""Vectorized ensembles of Markovian reward MLPs and the Bradley-Terry preference losses.

An ensemble of E members is one module with stacked weights ``(E, in, out)``: one ``baddbmm`` per layer runs
every member at once, and one Adam over the stacked tensors equals E independent Adams (Adam is elementwise).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from sb3_pref.precision import in_fp32

KINDS = ("exp", "linear")
LINEAR_EPS = 1e-6  # the eps of P(2 > 1) = sum r2 / (sum r1 + sum r2 + eps)


class EnsembleLinear(nn.Module):
    """E independent ``nn.Linear`` layers stored as ``weight (E, in, out)`` and ``bias (E, 1, out)``."""

    def __init__(self, n_members: int, in_features: int, out_features: int, generator: torch.Generator | None = None):
        super().__init__()
        self.n_members, self.in_features, self.out_features = n_members, in_features, out_features
        self.weight = nn.Parameter(torch.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(n_members, 1, out_features))
        self.reset_parameters(generator)

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        # nn.Linear's default: kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(fan_in), 1/sqrt(fan_in)), same for the bias
        bound = 1.0 / math.sqrt(self.in_features)
        with torch.no_grad():
            self.weight.uniform_(-bound, bound, generator=generator)
            self.bias.uniform_(-bound, bound, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: (E, B, in) per-member inputs, or (B, in) shared by all members -> (E, B, out)."""
        if x.dim() == 2:
            return torch.matmul(x, self.weight) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleMLP(nn.Module):
    """E reward MLPs (obs + act) -> hidden ... -> 1 with ReLU; output ``tanh`` (exp) or ``1 + tanh`` (linear)."""

    def __init__(
        self,
        n_members: int,
        in_features: int,
        hidden_sizes: Sequence[int] = (256, 256),
        kind: str = "exp",
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        self.kind = kind
        sizes = [in_features, *hidden_sizes, 1]
        self.layers = nn.ModuleList(EnsembleLinear(n_members, a, b, generator) for a, b in itertools.pairwise(sizes))

    @property
    def n_members(self) -> int:
        return self.layers[0].n_members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(E, B, in) or (B, in) -> per-step rewards (E, B).

        Under bf16 autocast the hidden layers run in bf16 and the output layer in fp32, so that per-step
        rewards (summed over segments) carry fp32 precision."""
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        out = self.layers[-1]
        if x.dim() == 3 and out.out_features == 1 and torch.is_autocast_enabled(x.device.type):
            # bf16 training: the one-column layer as a broadcast product and a sum. MKL's bmm with one column takes
            # a slow path, forward and backward (a third of the step; docs/precision.md, "The reward step's output
            # layer"). Without autocast (fp32 training, every prediction) the layer runs as before, bit for bit.
            y = in_fp32(lambda z: torch.sum(z * out.weight.transpose(1, 2), -1) + out.bias[..., 0], x)
        else:
            y = in_fp32(out, x).squeeze(-1)
        return output_activation(y, self.kind)

    def member(self, i: int) -> nn.Sequential:
        """Member ``i`` as a plain ``nn.Sequential`` of ``nn.Linear`` (a copy; the output activation is not included)."""
        modules: list[nn.Module] = []
        for j, layer in enumerate(self.layers):
            lin = nn.Linear(layer.in_features, layer.out_features)
            with torch.no_grad():
                lin.weight.copy_(layer.weight[i].T)
                lin.bias.copy_(layer.bias[i, 0])
            modules.append(lin)
            if j < len(self.layers) - 1:
                modules.append(nn.ReLU())
        return nn.Sequential(*modules).to(layer.weight.device)


def output_activation(x: torch.Tensor, kind: str) -> torch.Tensor:
    """tanh in [-1, 1] for the exp (score) form, 1 + tanh in [0, 2] for the linear (reward) form."""
    return torch.tanh(x) if kind == "exp" else 1.0 + torch.tanh(x)


def preference_prob(ret_1: torch.Tensor, ret_2: torch.Tensor, kind: str) -> torch.Tensor:
    """Bradley-Terry P(second preferred) from segment returns (paper Eq. 1 with phi = exp or phi = identity)."""
    if kind == "exp":
        return torch.sigmoid(ret_2 - ret_1)
    return ret_2 / (ret_1 + ret_2 + LINEAR_EPS)


def preference_loss(ret_1: torch.Tensor, ret_2: torch.Tensor, mu: torch.Tensor, kind: str) -> torch.Tensor:
    """Elementwise BCE(P(2 > 1), mu); ``mu`` = P(second preferred), ties are 0.5."""
    if kind == "exp":
        return F.binary_cross_entropy_with_logits(ret_2 - ret_1, mu, reduction="none")
    p = preference_prob(ret_1, ret_2, kind).clamp(0.0, 1.0)
    return F.binary_cross_entropy(p, mu, reduction="none")
