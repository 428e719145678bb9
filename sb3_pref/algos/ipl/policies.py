"""IPL networks: IPL-IQL uses exactly IQL's actor, twin Q critics (+ target) and value network.

Only the optimizer differs: V has its own parameter group, so ``IPL.train`` can step V before it computes the
Q and actor losses (the reference ``IPL_IQL.train_step`` has one optimizer per network and steps V first).
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_pref.algos.iql.fused import ONLINE_Q, VALUE
from sb3_pref.algos.iql.policies import IQLPolicy, _leaf

GROUP_NAMES = ("value", "critic", "actor")


class IPLPolicy(IQLPolicy):
    """``IQLPolicy`` under IPL's name: Q and V define the implicit reward r(s, a) = Q(s, a) - gamma V(s').

    ``optimizer`` has three parameter groups, ``value``, ``critic`` (the online Q critics) and ``actor``, in that
    order (IQL's has two: critics and V together, and the actor). Adam is elementwise, so stepping the groups
    one after the other equals three Adam optimizers with the same settings.
    """

    def _build_optimizer(self) -> None:
        if not self.flat_:  # before flatten_parameters_: the networks' own tensors
            groups = {
                "value": list(self.value_net.parameters()),
                "critic": list(self.critic.parameters()),
                "actor": list(self.actor.parameters()),
            }
        else:  # V and the critics share one flat buffer: give each its own leaf over its slice
            if self.fused_ is not None:
                layout = self.fused_
                value = _leaf(layout.members(VALUE, 1), layout.members(VALUE, 1, grad=True))
                critic = _leaf(layout.members(ONLINE_Q, 2), layout.members(ONLINE_Q, 2, grad=True))
            else:  # flat_["critic"] is [online critics | V]
                flat, n = self.flat_["critic"], self.n_critic_
                assert flat.grad is not None
                value = _leaf(flat.detach()[n:], flat.grad[n:])
                critic = _leaf(flat.detach()[:n], flat.grad[:n])
            groups = {"value": [value], "critic": [critic], "actor": [self.flat_["actor"]]}
        self.optimizer = self.optimizer_class(
            [{"params": params, "name": name} for name, params in groups.items()], lr=self._lr0, **self.optimizer_kwargs
        )
        if self.flat_:
            # the .grad of every network tensor is a view of a flat buffer: zero_grad(set_to_none=True) would
            # detach them and silently stop learning (as in IQLPolicy)
            zero_grad = self.optimizer.zero_grad
            self.optimizer.zero_grad = lambda set_to_none=False: zero_grad(set_to_none=False)  # type: ignore[method-assign]

    def upgrade_optimizer_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """An optimizer ``state_dict`` of IQL's two groups (critics + V in one flat buffer, actor), as IPL models
        saved before V got its own group have, in this policy's three groups; any other state is returned as is.
        Adam's moments are split where the buffer splits (fused layout: V first; otherwise the critics first)."""
        groups = state["param_groups"]
        if len(groups) != 2 or len(groups[0]["params"]) != 1 or not self.flat_:
            return state
        (both,), actor = groups[0]["params"], groups[1]["params"]
        n_value = self.optimizer.param_groups[0]["params"][0].numel()

        def split(x: Any) -> tuple[Any, Any]:
            if not th.is_tensor(x) or x.dim() == 0:  # Adam's step count: the same for both
                return x, x.clone() if th.is_tensor(x) else x
            if self.fused_ is not None:
                return x[:n_value].clone(), x[n_value:].clone()
            return x[x.numel() - n_value :].clone(), x[: x.numel() - n_value].clone()

        new_state: dict[Any, Any] = {}
        if both in state["state"]:
            parts = {k: split(v) for k, v in state["state"][both].items()}
            new_state[0] = {k: v for k, (v, _) in parts.items()}
            new_state[1] = {k: q for k, (_, q) in parts.items()}
        for i, p in enumerate(actor):
            if p in state["state"]:
                new_state[2 + i] = state["state"][p]
        return {
            "state": new_state,
            "param_groups": [
                {**groups[0], "params": [0], "name": "value"},
                {**groups[0], "params": [1], "name": "critic"},
                {**groups[1], "params": list(range(2, 2 + len(actor)))},
            ],
        }


MlpPolicy = IPLPolicy
