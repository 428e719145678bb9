"""SAC's hand-written fused training step: the networks in two flat buffers and their update without autograd.

``stable_baselines3.SAC.train`` is the specification: ``FusedSACUpdate`` computes the same entropy-coefficient,
critic and actor losses, their gradients in closed form, the same three Adam steps and the same Polyak update.
tests/test_sac_fused.py holds it to SB3's ``train()`` (losses and weights after several steps from the same
weights, batches and noise). docs/datasets.md ("The fused SAC update") has the measured speed.

- ``FusedSACLayout``: the actor (one MLP with its mean and log-std heads) in one buffer, the critics (targets
  first, then the online ones, layer-major so that one layer of any run of members is one contiguous block) in
  another; the SB3 modules' parameters become views of them. Every layer is stored ``(in + 1, out)``, the bias as
  the last row, so inputs carry a column of ones and a layer's forward, and its weight-and-bias gradient, is one
  matmul. Every parameter view is dense (a transposed block or a row): torch's fused CPU Adam walks raw memory
  and would misplace updates on a view with gaps.
- ``FusedSACUpdate``: one gradient step (SB3's order: entropy coefficient, critics, actor, targets). Its products
  on fixed buffers are bound once to a GEMM route (sb3_pref/gemm.py: ``gemm=``, else ``SB3_PREF_GEMM``, default
  ``"mkl"``: the plain ``torch.mm`` / ``torch.bmm`` calls).
- ``AdamStep``: ``optimizer.step`` of a plain ``torch.optim.Adam`` as one ``torch._fused_adam_`` call on the
  optimizer's own state.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable

import torch as th
import torch.optim.optimizer as _optim
from torch import nn

from sb3_pref.gemm import bind_bmm, resolve_gemm

_HALF_LOG_2PI = math.log(math.sqrt(2 * math.pi))  # as in torch.distributions.Normal.log_prob


def _mlp_linears(seq: nn.Module, final_relu: bool) -> list[nn.Linear] | None:
    """The ``nn.Linear`` layers of ``Linear, ReLU, Linear, ReLU, ...`` (ending in a ReLU or a Linear), else None."""
    mods = list(seq.children()) if isinstance(seq, nn.Sequential) else [seq]
    if not mods or len(mods) % 2 != (0 if final_relu else 1):
        return None
    for i, m in enumerate(mods):
        want = nn.Linear if i % 2 == 0 else nn.ReLU
        if type(m) is not want:
            return None
    return [m for m in mods if isinstance(m, nn.Linear)]


class FusedSACLayout:
    """The actor and the critics of an SB3 ``SACPolicy`` (ReLU MLPs) as views of flat buffers.

    A hidden layer is stored ``(in + 1, out)`` (the bias as its last row), an output layer transposed,
    ``(out, in + 1)`` (the bias as its last column: its forward ``W h^T`` is a wide matmul, not a 1- or 4-column
    one). Actor (``actor_data``): the hidden layers of ``dims_pi = [obs, *net_arch_pi]``, then the mean and log-std
    heads as one ``(2 act, last + 1)`` output layer. Critics (``critic_data``): the online critics' region, then
    the targets' region laid out alike, each layer-major (layer ``i`` of the ``n`` critics is one contiguous
    ``(n, in + 1, out)`` block), ``dims_qf = [obs + act, *net_arch_qf, 1]``. ``actor_grad`` and ``critic_grad``
    (the online region) share the layouts, so each optimizer's parameters, gradients and moments are each one
    flat tensor.
    """

    def __init__(self, actor: nn.Module, critic: nn.Module, critic_target: nn.Module) -> None:
        hidden_pi = _mlp_linears(actor.latent_pi, final_relu=True)
        q_nets = [_mlp_linears(q, final_relu=False) for q in critic.q_networks]
        q_targets = [_mlp_linears(q, final_relu=False) for q in critic_target.q_networks]
        assert hidden_pi is not None and all(q is not None for q in q_nets + q_targets)
        p = actor.mu.weight
        self.obs_dim, self.act_dim = hidden_pi[0].in_features, actor.mu.out_features
        self.n_critics = n = len(q_nets)
        self.dims_pi = [self.obs_dim, *(lin.out_features for lin in hidden_pi)]
        self.dims_qf = [q_nets[0][0].in_features, *(lin.out_features for lin in q_nets[0])]
        a, last = self.act_dim, self.dims_pi[-1]

        def zeros(size: int) -> th.Tensor:
            return th.zeros(size, device=p.device, dtype=p.dtype)

        self.pi_offsets, size = [], 0
        for d_in, d_out in itertools.pairwise(self.dims_pi):
            self.pi_offsets.append(size)
            size += (d_in + 1) * d_out
        self.head_offset = size
        self.actor_data, self.actor_grad = zeros(size + 2 * a * (last + 1)), zeros(size + 2 * a * (last + 1))
        self.qf_offsets, size = [], 0
        for d_in, d_out in itertools.pairwise(self.dims_qf):
            self.qf_offsets.append(size)
            size += n * (d_in + 1) * d_out
        self.qf_region = size
        self.critic_data, self.critic_grad = zeros(2 * size), zeros(size)

        self.actor_params: list[nn.Parameter] = []
        for i, lin in enumerate(hidden_pi):
            blk = self.actor_block(i)
            self._bind_(lin, blk[:-1].T, blk[-1], self.actor_params)
        heads = self.head_block()
        for j, lin in enumerate((actor.mu, actor.log_std)):
            self._bind_(lin, heads[j * a : (j + 1) * a, :-1], heads[j * a : (j + 1) * a, -1], self.actor_params)
        self.critic_params: list[nn.Parameter] = []
        for target, nets in ((False, q_nets), (True, q_targets)):
            out: list[nn.Parameter] = [] if target else self.critic_params
            for k, q in enumerate(nets):
                for i, lin in enumerate(q):
                    blk = self.critic_block(i, target)[k]
                    if i < len(q) - 1:
                        self._bind_(lin, blk[:-1].T, blk[-1], out)
                    else:
                        self._bind_(lin, blk[:, :-1], blk[:, -1], out)

    @staticmethod
    def _bind_(lin: nn.Linear, weight: th.Tensor, bias: th.Tensor, out: list) -> None:
        """Make ``lin``'s weight and bias the views ``weight`` and ``bias`` (their values copied in)."""
        for param, view in ((lin.weight, weight), (lin.bias, bias)):
            view.copy_(param.data)
            param.data = view
            out.append(param)

    def actor_block(self, layer: int, grad: bool = False) -> th.Tensor:
        """Hidden layer ``layer`` of the actor, ``(in + 1, out)``."""
        buf, (d_in, d_out) = self.actor_grad if grad else self.actor_data, self.dims_pi[layer : layer + 2]
        off = self.pi_offsets[layer]
        return buf[off : off + (d_in + 1) * d_out].view(d_in + 1, d_out)

    def head_block(self, grad: bool = False) -> th.Tensor:
        """The mean (rows ``0 .. act - 1``) and log-std heads, ``(2 act, last + 1)``."""
        buf, cols = self.actor_grad if grad else self.actor_data, self.dims_pi[-1] + 1
        return buf[self.head_offset :].view(2 * self.act_dim, cols)

    def critic_block(self, layer: int, target: bool = False, grad: bool = False) -> th.Tensor:
        """Layer ``layer`` of the ``n`` online (or target) critics: hidden ``(n, in + 1, out)``, output
        ``(n, 1, in + 1)``; ``grad``: of the online critics' gradient."""
        buf = self.critic_grad if grad else self.critic_data
        d_in, d_out = self.dims_qf[layer : layer + 2]
        off = self.qf_offsets[layer] + (self.qf_region if target else 0)
        blk = buf[off : off + self.n_critics * (d_in + 1) * d_out]
        if layer == len(self.qf_offsets) - 1:
            return blk.view(self.n_critics, d_out, d_in + 1)
        return blk.view(self.n_critics, d_in + 1, d_out)

    def polyak_(self, tau: float) -> None:
        """SB3's ``polyak_update`` (``target = target * (1 - tau) + tau * online``) over the targets' region."""
        target, online = self.critic_data[self.qf_region :], self.critic_data[: self.qf_region]
        target.mul_(1 - tau)
        th.add(target, online, alpha=tau, out=target)


def adam_unsupported_reason(optimizer: th.optim.Optimizer, params: list[th.Tensor]) -> str | None:
    """Why ``AdamStep`` cannot stand in for ``optimizer.step()`` over ``params``, or None."""
    d = optimizer.defaults
    if type(optimizer) is not th.optim.Adam:
        return f"optimizer {type(optimizer).__name__} (plain torch.optim.Adam is fused)"
    flags = ("amsgrad", "maximize", "capturable", "differentiable", "decoupled_weight_decay")
    if any(d.get(f) for f in flags):
        return f"Adam options {[f for f in flags if d.get(f)]}"
    if optimizer._optimizer_step_pre_hooks or optimizer._optimizer_step_post_hooks:
        return "optimizer step hooks"
    if len(optimizer.param_groups) != 1 or {id(p) for p in optimizer.param_groups[0]["params"]} != {id(p) for p in params}:
        return "optimizer parameter groups (one group over the network's parameters is fused)"
    return None


class AdamStep:
    """``optimizer.step()`` of a plain one-group ``torch.optim.Adam`` whose parameters are views of ``data``, as
    one ``torch._fused_adam_`` call on flat tensors: ``data``, its gradient ``grad`` and the moments, which the
    optimizer's own state holds as views (so ``state_dict``/``load_state_dict`` and SB3's own ``train()`` see the
    same numbers). Elementwise, so the same arithmetic as the fused Adam on each parameter."""

    def __init__(self, optimizer: th.optim.Optimizer, params: list[th.Tensor], data: th.Tensor,
                 grad: th.Tensor) -> None:  # fmt: skip
        self.optimizer, self.params, self.data, self.grad = optimizer, params, data, grad
        self.exp_avg, self.exp_avg_sq = th.zeros_like(data), th.zeros_like(data)
        self.steps: list[th.Tensor] = []
        self._views: list[tuple[th.Tensor, th.Tensor]] = []
        self._state: dict | None = None

    def _view(self, flat: th.Tensor, p: th.Tensor) -> th.Tensor:
        return flat.as_strided(p.shape, p.stride(), flat.storage_offset() + p.storage_offset() - self.data.storage_offset())

    def refresh(self) -> None:
        """Point the optimizer's state at the flat moments (copying in any it holds, e.g. after
        ``load_state_dict``); call once per ``train()``."""
        state = self.optimizer.state
        if state is self._state and all(state[p].get("exp_avg") is m and state[p].get("exp_avg_sq") is v
                                        for p, (m, v) in zip(self.params[:1], self._views, strict=False)):  # fmt: skip
            return  # as the last call left it (load_state_dict makes a new state dict)
        self._state, self._views = state, []
        for p in self.params:
            st = state[p]
            if "step" not in st:
                st["step"] = th.zeros((), dtype=_optim._get_scalar_dtype(), device=p.device)
            for key, flat in (("exp_avg", self.exp_avg), ("exp_avg_sq", self.exp_avg_sq)):
                view, held = self._view(flat, p), st.get(key)
                if held is None:
                    view.zero_()
                elif held.data_ptr() != view.data_ptr() or held.stride() != view.stride():
                    view.copy_(held)
                st[key] = view
            self._views.append((st["exp_avg"], st["exp_avg_sq"]))
        self.steps = [state[p]["step"] for p in self.params]
        if len({float(s) for s in self.steps}) != 1:
            raise RuntimeError(f"the parameters of {type(self.optimizer).__name__} hold different step counts")

    def __call__(self) -> None:
        group = self.optimizer.param_groups[0]
        th._foreach_add_(self.steps, 1)
        beta1, beta2 = group["betas"]
        th._fused_adam_(
            [self.data], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.steps[0]], amsgrad=False,
            lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
            maximize=False, grad_scale=None, found_inf=None,
        )  # fmt: skip


def _with_ones(*shape: int, like: th.Tensor) -> th.Tensor:
    x = th.zeros(shape, device=like.device, dtype=like.dtype)
    x[..., -1] = 1.0  # the bias input
    return x


class FusedSACUpdate:
    """One SB3 SAC gradient step over a ``FusedSACLayout``, without autograd; every buffer made once for
    ``batch_size``.

    Per step: the actor on ``[obs; next_obs]`` (one matmul chain over ``2 B`` rows), the squashed Gaussian's
    actions and log-probabilities from noise ``N(0, 1)`` drawn as SB3 draws it (``obs``'s first), the
    entropy-coefficient step, the target and online critics' forwards, the critic loss's gradient and backward,
    the critic step, the (updated) online critics on ``(obs, actor action)`` and their backward to the action
    only, the actor's backward and step. The caller does the Polyak update (``layout.polyak_``).
    """

    def __init__(self, layout: FusedSACLayout, batch_size: int, log_std_bounds: tuple[float, float],
                 epsilon: float, gemm: str | None = None) -> None:  # fmt: skip
        self.layout, self.batch_size = layout, batch_size
        self.log_std_min, self.log_std_max = log_std_bounds
        self.epsilon = epsilon
        like = layout.actor_data
        self.gemm = resolve_gemm(gemm, like.device, like.dtype)
        b, n, d, a = batch_size, layout.n_critics, layout.obs_dim, layout.act_dim

        def buf(*shape: int) -> th.Tensor:
            return th.zeros(shape, device=like.device, dtype=like.dtype)

        # actor on [obs; next_obs]: inputs with their ones column, pre-activations, post-ReLU (+ ones), heads
        dp = layout.dims_pi
        self.x_pi = _with_ones(2 * b, d + 1, like=like)
        self.pre_pi = [buf(2 * b, w) for w in dp[1:]]
        self.h_pi = [_with_ones(2 * b, w + 1, like=like) for w in dp[1:]]
        self.w_pi = [layout.actor_block(i) for i in range(len(dp) - 1)]
        self.g_pi = [layout.actor_block(i, grad=True) for i in range(len(dp) - 1)]
        self.heads, self.g_heads = layout.head_block(), layout.head_block(grad=True)
        self.heads_out = buf(2 * a, 2 * b)  # (mean; log std) x (obs; next_obs), transposed
        self.noise = buf(2 * b, a)
        self.d_heads = buf(2 * a, b)
        self.d_h_pi = [buf(b, w) for w in dp[1:]]

        # critics: the targets read (next_obs, next action), the online ones (obs, action), then again
        # (obs, actor action) after their step
        dq = layout.dims_qf
        n_hidden = len(dq) - 2

        def acts(members: int) -> tuple[th.Tensor, list[th.Tensor], list[th.Tensor], th.Tensor]:
            return (_with_ones(members, b, dq[0] + 1, like=like), [buf(members, b, w) for w in dq[1:-1]],
                    [_with_ones(members, b, w + 1, like=like) for w in dq[1:-1]], buf(members, 1, b))  # fmt: skip

        self.q_target, self.q_online, self.q_pi = acts(n), acts(n), acts(n)
        # where each forward's inputs go: (obs or next_obs part, action part) of the first layer's input
        self.in_target = (self.q_target[0][:, :, :d], self.q_target[0][:, :, d:-1])
        self.in_online = (self.q_online[0][:, :, :d], self.q_online[0][:, :, d:-1])
        self.in_pi = (self.q_pi[0][:, :, :d], self.q_pi[0][:, :, d:-1])
        self.in_actor = (self.x_pi[:b, :d], self.x_pi[b:, :d])
        self.w_q = [layout.critic_block(i) for i in range(n_hidden + 1)]
        self.w_q_target = [layout.critic_block(i, target=True) for i in range(n_hidden + 1)]
        self.g_q = [layout.critic_block(i, grad=True) for i in range(n_hidden + 1)]
        self.d_q = buf(n, 1, b)
        self.d_h_q = [buf(n, b, w) for w in dq[1:-1]]
        self.d_act = buf(b, a)

        # the products on fixed buffers, bound once (the minimum critic's backward to the action gathers rows
        # that change every step and stays on torch.mm)
        self._fwd_pi = self._forward_plan((self.x_pi, self.pre_pi, self.h_pi, self.heads_out), [*self.w_pi, self.heads])
        self._fwd_target = self._forward_plan(self.q_target, self.w_q_target)
        self._fwd_online = self._forward_plan(self.q_online, self.w_q)
        self._fwd_q_pi = self._forward_plan(self.q_pi, self.w_q)
        x_q, _, hidden_q, _ = self.q_online
        self._q_out_grad = self._mm(self.d_q, hidden_q[-1], self.g_q[-1])
        self._bwd_q = self._backward_plan(self.w_q[:-1], [x_q, *hidden_q[:-1]], self.d_h_q, self.g_q[:-1])
        self._heads_grad = self._mm(self.d_heads, self.h_pi[-1][:b], self.g_heads)
        self._heads_in_grad = self._mm(self.d_heads.T, self.heads[:, :-1], self.d_h_pi[-1])
        self._bwd_pi = self._backward_plan(self.w_pi, [self.x_pi[:b], *(h[:b] for h in self.h_pi[:-1])],
                                           self.d_h_pi, self.g_pi)  # fmt: skip

    def _mm(self, a: th.Tensor, b: th.Tensor, out: th.Tensor) -> Callable[[], None]:
        """``out = a @ b`` on the update's route, bound to these buffers; 2-D products on ``"mkl"`` stay ``torch.mm``."""
        if a.dim() == 3:
            return bind_bmm(self.gemm, a, b, out)
        if self.gemm == "mkl":
            return functools.partial(th.mm, a, b, out=out)
        return bind_bmm(self.gemm, a[None], b[None], out[None])

    def _forward_plan(self, acts: tuple, weights: list[th.Tensor]) -> list[tuple]:
        """Hidden layers (matmul into the pre-activations, ReLU into the next input past its ones column), then
        the transposed output layer: ``out = W h^T``."""
        x, pre, hidden, out = acts
        plan = []
        for w, p, h in zip(weights, pre, hidden, strict=False):
            plan.append((self._mm(x, w, p), p, h[..., :-1]))
            x = h
        return [*plan, (self._mm(weights[-1], x.transpose(-2, -1), out), None, None)]

    def _backward_plan(self, weights: list[th.Tensor], inputs: list[th.Tensor], d_h: list[th.Tensor],
                       grads: list[th.Tensor]) -> list[tuple]:  # fmt: skip
        """Down the hidden ``weights`` from the gradient in ``d_h[-1]`` (the last hidden layer's output, after its
        ReLU's backward); ``inputs[i]`` is layer ``i``'s input (ones column included). Per layer, last first: the
        weight-gradient product into ``grads[i]``, and below the first layer the input-gradient product into
        ``d_h[i - 1]`` (the bias row dropped) with the ReLU mask of its input."""
        plan = []
        for i in range(len(weights) - 1, -1, -1):
            x = inputs[i]
            w_grad = self._mm(x.transpose(-2, -1), d_h[i], grads[i])
            if i == 0:
                plan.append((w_grad, None, None, None))
                break
            in_grad = self._mm(d_h[i], weights[i][..., :-1, :].transpose(-2, -1), d_h[i - 1])
            plan.append((w_grad, in_grad, d_h[i - 1], x[..., :-1]))
        return plan

    @staticmethod
    def _forward(plan: list[tuple]) -> None:
        for matmul, pre, relu_out in plan:
            matmul()
            if relu_out is not None:
                th.clamp_min(pre, 0.0, out=relu_out)

    @staticmethod
    def _backward(plan: list[tuple]) -> None:
        for w_grad, in_grad, d_h, mask in plan:
            w_grad()
            if in_grad is not None:
                in_grad()
                th.ops.aten.threshold_backward.grad_input(d_h, mask, 0.0, grad_input=d_h)

    def _output_backward(self, d_out: th.Tensor, w_out: th.Tensor, h: th.Tensor, d_h: th.Tensor) -> th.Tensor:
        """Through a critic output layer (one output): ``d_h = d_out^T w`` (an outer product) and ReLU's backward."""
        th.mul(d_out.transpose(1, 2), w_out[..., :-1], out=d_h)
        return th.ops.aten.threshold_backward.grad_input(d_h, h[..., :-1], 0.0, grad_input=d_h)

    def __call__(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor,
                 not_done_discount: th.Tensor, log_ent_coef: th.Tensor | None, ent_coef_fixed: th.Tensor | None,
                 target_entropy: float, ent_coef_grad: th.Tensor | None, ent_coef_step, critic_step, actor_step,
                 losses: th.Tensor) -> None:  # fmt: skip
        """One gradient step; adds (ent_coef, ent_coef_loss, critic_loss, actor_loss) to ``losses``."""
        b, n, d, a = self.batch_size, self.layout.n_critics, self.layout.obs_dim, self.layout.act_dim
        inv_b = 1.0 / b

        # actor on [obs; next_obs]; u = mean + std * eps, a = tanh(u); (act, 2 B) layout
        self.in_actor[0].copy_(obs)
        self.in_actor[1].copy_(next_obs)
        self._forward(self._fwd_pi)
        mean, log_std_raw = self.heads_out[:a], self.heads_out[a:]
        log_std = log_std_raw.clamp(self.log_std_min, self.log_std_max)
        std = log_std.exp()
        self.noise[:b].normal_()  # SB3: the actor's sample on obs, then on next_obs
        self.noise[b:].normal_()
        eps = self.noise.T
        u = th.addcmul(mean, eps, std)
        act = th.tanh(u)
        one_m_a2 = 1.0 - act.square()
        # log N(u; mean, std) - sum_j log(1 - tanh(u_j)^2 + epsilon), per sample
        log_prob = (eps.square().mul_(-0.5).sub_(log_std).sub_(_HALF_LOG_2PI)
                    .sub_(th.log(one_m_a2 + self.epsilon))).sum(0)  # fmt: skip
        log_prob_pi, log_prob_next = log_prob[:b], log_prob[b:]

        # entropy coefficient: L = -mean(log_alpha (log_prob + target_entropy)), alpha taken before its step
        if log_ent_coef is not None:
            ent_coef = log_ent_coef.detach().exp()
            mean_lp = (log_prob_pi + target_entropy).mean()
            losses[1].sub_(log_ent_coef.detach()[0] * mean_lp)
            th.neg(mean_lp, out=ent_coef_grad[0])
            ent_coef_step()
        else:
            ent_coef = ent_coef_fixed
        losses[0].add_(ent_coef.view(-1)[0])

        # critics: y = r + (1 - done) gamma (min_k Q_target_k(s', a') - alpha log_prob(a' | s'))
        self.in_target[0].copy_(next_obs)
        self.in_target[1].copy_(act[:, b:].T)
        self.in_online[0].copy_(obs)
        self.in_online[1].copy_(actions)
        self._forward(self._fwd_target)
        self._forward(self._fwd_online)
        q_t = self.q_target[3][:, 0]
        q_next = q_t.amin(0) if n > 1 else q_t[0].clone()
        target = th.addcmul(rewards, not_done_discount, q_next.sub_(log_prob_next * ent_coef))
        # L_Q = 0.5 sum_k mean((Q_k - y)^2): dL/dQ_k = (Q_k - y) / B
        q_err = self.q_online[3][:, 0] - target
        th.mul(q_err, inv_b, out=self.d_q[:, 0])
        losses[2].add_(q_err.square().sum(), alpha=0.5 * inv_b)
        hidden = self.q_online[2]
        self._q_out_grad()
        self._output_backward(self.d_q, self.w_q[-1], hidden[-1], self.d_h_q[-1])
        self._backward(self._bwd_q)
        critic_step()

        # actor: L = mean(alpha log_prob(a | s) - min_k Q_k(s, a)), a = tanh(mean + std eps), critics updated
        a_pi = act[:, :b]
        self.in_pi[0].copy_(obs)
        self.in_pi[1].copy_(a_pi.T)
        self._forward(self._fwd_q_pi)
        q_pi = self.q_pi[3][:, 0]
        q_min, k_min = q_pi.min(0) if n > 1 else (q_pi[0], None)
        losses[3].add_((log_prob_pi * ent_coef).sub_(q_min).sum(), alpha=inv_b)
        # dL/da = -(1 / B) dQ_k/da for the critic k that is the minimum at that sample: each sample goes back
        # through that critic only (its rows gathered), to the action only (this loss does not train the critics)
        _, _, hidden, _ = self.q_pi
        d_a = self.d_act
        for k in range(n):
            rows = None if n == 1 else (k_min == k).nonzero()[:, 0]
            if rows is not None and rows.numel() == 0:
                continue
            hs = [h[k] if rows is None else h[k].index_select(0, rows) for h in hidden]
            grad = th.ops.aten.threshold_backward(self.w_q[-1][k, :, :-1].mul(-inv_b).expand(len(hs[-1]), -1),
                                                   hs[-1][:, :-1], 0.0)  # fmt: skip
            for i in range(len(hs) - 1, 0, -1):
                grad = th.ops.aten.threshold_backward(grad.mm(self.w_q[i][k, :-1, :].T), hs[i - 1][:, :-1], 0.0)
            d_a_k = grad.mm(self.w_q[0][k, d:-1, :].T)
            if rows is None:
                d_a.copy_(d_a_k)
            else:
                d_a.index_copy_(0, rows, d_a_k)
        d_a = d_a.T
        # dL/du = dL/da (1 - a^2) + (alpha / B) 2 a (1 - a^2) / (1 - a^2 + epsilon)  (the squash correction)
        om = one_m_a2[:, :b]
        g_u = (a_pi * om).div_(om + self.epsilon).mul_(ent_coef * (2.0 * inv_b)).addcmul_(d_a, om)
        # the Gaussian term: zero gradient w.r.t. the mean, -alpha / B w.r.t. log std; du/dlog_std = std eps
        self.d_heads[:a].copy_(g_u)
        inside = log_std[:, :b] == log_std_raw[:, :b]  # the clamp passes the gradient only inside its bounds
        th.mul(g_u.mul_(eps[:, :b]).mul_(std[:, :b]).sub_(ent_coef * inv_b), inside, out=self.d_heads[a:])
        h_obs = self.h_pi[-1][:b]
        self._heads_grad()
        self._heads_in_grad()
        d_h = self.d_h_pi[-1]
        th.ops.aten.threshold_backward.grad_input(d_h, h_obs[:, :-1], 0.0, grad_input=d_h)
        self._backward(self._bwd_pi)
        actor_step()
