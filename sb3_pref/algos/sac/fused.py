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
- ``FusedSACUpdate``: one gradient step (SB3's order: entropy coefficient, critics, actor, targets).
- ``AdamStep``: ``optimizer.step`` of a plain ``torch.optim.Adam`` as one ``torch._fused_adam_`` call on the
  optimizer's own state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch as th
import torch.optim.optimizer as _optim
from torch import nn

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


def _blocks(dims: Sequence[int], n: int) -> tuple[list[int], int]:
    """Offsets of the layers ``pairwise(dims)`` of ``n`` members stored layer-major, and the total size."""
    offsets, size = [], 0
    for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
        offsets.append(size)
        size += n * (d_in + 1) * d_out
    return offsets, size


class FusedSACLayout:
    """The actor and the critics of an SB3 ``SACPolicy`` (ReLU MLPs) as views of two flat buffers.

    Actor: ``dims_pi = [obs, *net_arch_pi]`` hidden layers, then the mean and log-std heads, each
    ``(last + 1, act)``. Critics: ``2 n`` members (target 0..n-1, online 0..n-1) of ``dims_qf = [obs + act,
    *net_arch_qf, 1]``. ``actor_data``/``actor_grad`` and ``critic_data``/``critic_grad`` share their layouts.
    """

    def __init__(self, actor: nn.Module, critic: nn.Module, critic_target: nn.Module) -> None:
        hidden_pi = _mlp_linears(actor.latent_pi, final_relu=True)
        q_nets = [_mlp_linears(q, final_relu=False) for q in critic.q_networks]
        q_targets = [_mlp_linears(q, final_relu=False) for q in critic_target.q_networks]
        assert hidden_pi is not None and all(q is not None for q in q_nets + q_targets)
        p = actor.mu.weight
        self.obs_dim, self.act_dim = hidden_pi[0].in_features, actor.mu.out_features
        self.n_critics = len(q_nets)
        self.dims_pi = [self.obs_dim, *(lin.out_features for lin in hidden_pi)]
        self.dims_qf = [q_nets[0][0].in_features, *(lin.out_features for lin in q_nets[0])]
        a, last = self.act_dim, self.dims_pi[-1]
        self.pi_offsets, size = _blocks(self.dims_pi, 1)
        self.head_offsets = [size, size + (last + 1) * a]
        self.actor_data = th.zeros(size + 2 * (last + 1) * a, device=p.device, dtype=p.dtype)
        self.actor_grad = th.zeros_like(self.actor_data)
        self.qf_offsets, size = _blocks(self.dims_qf, 2 * self.n_critics)
        self.critic_data = th.zeros(size, device=p.device, dtype=p.dtype)
        self.critic_grad = th.zeros_like(self.critic_data)

        self.actor_params: list[tuple[nn.Parameter, th.Tensor]] = []  # (parameter, its gradient view)
        for i, lin in enumerate(hidden_pi):
            self._bind_(lin, self.actor_block(i), self.actor_block(i, grad=True), self.actor_params)
        for j, lin in enumerate((actor.mu, actor.log_std)):
            self._bind_(lin, self.head_block(j), self.head_block(j, grad=True), self.actor_params)
        self.critic_params: list[tuple[nn.Parameter, th.Tensor]] = []
        target_params: list[tuple[nn.Parameter, th.Tensor]] = []
        for k, (q, q_t) in enumerate(zip(q_nets, q_targets, strict=True)):
            for i, (lin, lin_t) in enumerate(zip(q, q_t, strict=True)):
                member = self.n_critics + k
                self._bind_(lin, self.critic_block(i, member)[0], self.critic_block(i, member, grad=True)[0],
                            self.critic_params)  # fmt: skip
                self._bind_(lin_t, self.critic_block(i, k)[0], None, target_params)

    @staticmethod
    def _bind_(lin: nn.Linear, block: th.Tensor, grad: th.Tensor | None, out: list) -> None:
        """Make ``lin``'s weight ``block[:-1].T`` and bias ``block[-1]`` (and their gradients) views."""
        for param, view, g in ((lin.weight, block[:-1].T, None if grad is None else grad[:-1].T),
                               (lin.bias, block[-1], None if grad is None else grad[-1])):  # fmt: skip
            view.copy_(param.data)
            param.data = view
            out.append((param, g))

    def actor_block(self, layer: int, grad: bool = False) -> th.Tensor:
        buf, (d_in, d_out) = self.actor_grad if grad else self.actor_data, self.dims_pi[layer : layer + 2]
        off = self.pi_offsets[layer]
        return buf[off : off + (d_in + 1) * d_out].view(d_in + 1, d_out)

    def head_block(self, head: int, grad: bool = False) -> th.Tensor:
        """The mean (0) or log-std (1) head, ``(last + 1, act)``."""
        buf, rows = self.actor_grad if grad else self.actor_data, self.dims_pi[-1] + 1
        off = self.head_offsets[head]
        return buf[off : off + rows * self.act_dim].view(rows, self.act_dim)

    def critic_block(self, layer: int, first: int, n: int = 1, grad: bool = False) -> th.Tensor:
        """Layer ``layer`` of critic members ``first .. first + n - 1``, ``(n, in + 1, out)``, contiguous."""
        buf, (d_in, d_out) = self.critic_grad if grad else self.critic_data, self.dims_qf[layer : layer + 2]
        blk = (d_in + 1) * d_out
        off = self.qf_offsets[layer] + first * blk
        return buf[off : off + n * blk].view(n, d_in + 1, d_out)

    def polyak_(self, tau: float) -> None:
        """SB3's ``polyak_update`` (``target = target * (1 - tau) + tau * online``), one layer at a time."""
        n = self.n_critics
        for i in range(len(self.qf_offsets)):
            target, online = self.critic_block(i, 0, n), self.critic_block(i, n, n)
            target.mul_(1 - tau)
            th.add(target, online, alpha=tau, out=target)


class AdamStep:
    """``optimizer.step()`` for a plain ``torch.optim.Adam`` (no amsgrad, maximize, capturable, differentiable or
    hooks) as one ``torch._fused_adam_`` call per group over ``grads`` (parameter -> gradient tensor), on the
    optimizer's own state (created as torch creates it if missing, its moments given the parameter's strides).
    Any other optimizer: its ``step()`` after pointing ``.grad`` at ``grads``."""

    def __init__(self, optimizer: th.optim.Optimizer, grads: dict[nn.Parameter, th.Tensor]) -> None:
        self.optimizer, self.grads = optimizer, grads
        d = optimizer.defaults
        self.plain = (
            type(optimizer) is th.optim.Adam and not d.get("amsgrad") and not d.get("maximize")
            and not d.get("capturable") and not d.get("differentiable") and not d.get("decoupled_weight_decay")
            and not optimizer._optimizer_step_pre_hooks and not optimizer._optimizer_step_post_hooks
            and not _optim._global_optimizer_pre_hooks and not _optim._global_optimizer_post_hooks
        )  # fmt: skip
        self.groups: list[tuple] = []

    def refresh(self) -> None:
        """Re-read the optimizer's groups and state (call once per ``train()``: ``load_state_dict`` replaces them)."""
        self.groups = []
        if not self.plain:
            return
        for group in self.optimizer.param_groups:
            params = [p for p in group["params"] if p in self.grads]
            for p in params:
                st = self.optimizer.state[p]
                if "step" not in st:
                    st["step"] = th.zeros((), dtype=_optim._get_scalar_dtype(is_fused=True), device=p.device)
                for key in ("exp_avg", "exp_avg_sq"):
                    m = st.get(key)
                    if m is None:
                        st[key] = th.zeros_like(p, memory_format=th.preserve_format)
                    elif m.stride() != p.stride():  # e.g. loaded from a model whose parameters were contiguous
                        st[key] = th.empty_like(p).copy_(m)
            sts = [self.optimizer.state[p] for p in params]
            self.groups.append((group, params, [self.grads[p] for p in params], [s["exp_avg"] for s in sts],
                                [s["exp_avg_sq"] for s in sts], [s["step"] for s in sts]))  # fmt: skip

    def __call__(self) -> None:
        if not self.plain:
            for p, g in self.grads.items():
                p.grad = g
            self.optimizer.step()
            return
        for group, params, grads, exp_avgs, exp_avg_sqs, steps in self.groups:
            th._foreach_add_(steps, 1)
            beta1, beta2 = group["betas"]
            th._fused_adam_(
                params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"], beta1=beta1,
                beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                grad_scale=None, found_inf=None,
            )  # fmt: skip


def _with_ones(*shape: int, like: th.Tensor) -> th.Tensor:
    x = th.zeros(shape, device=like.device, dtype=like.dtype)
    x[..., -1] = 1.0  # the bias input
    return x


class FusedSACUpdate:
    """One SB3 SAC gradient step over a ``FusedSACLayout``, without autograd; every buffer made once for
    ``batch_size``.

    Per step: the actor on ``[obs; next_obs]`` (one matmul chain over ``2 B`` rows), the squashed Gaussian's
    actions and log-probabilities from the noise ``N(0, 1)`` drawn as SB3 draws it (``obs`` first), the
    entropy-coefficient step, the target and online critics in one batched forward, the critic loss's gradient
    and backward, the critic step, the online critics (updated) on ``(obs, actor action)`` and their backward to
    the action only, the actor's backward and step, then the Polyak update.
    """

    def __init__(self, layout: FusedSACLayout, batch_size: int, log_std_bounds: tuple[float, float],
                 epsilon: float) -> None:  # fmt: skip
        self.layout, self.batch_size = layout, batch_size
        self.log_std_min, self.log_std_max = log_std_bounds
        self.epsilon = epsilon
        like = layout.actor_data
        b, n, d, a = batch_size, layout.n_critics, layout.obs_dim, layout.act_dim

        def buf(*shape: int) -> th.Tensor:
            return th.zeros(shape, device=like.device, dtype=like.dtype)

        # actor forward on [obs; next_obs]: inputs with their ones column, pre-activations, post-ReLU + ones
        dp = layout.dims_pi
        self.x_pi = _with_ones(2 * b, d + 1, like=like)
        self.pre_pi = [buf(2 * b, w) for w in dp[1:]]
        self.h_pi = [_with_ones(2 * b, w + 1, like=like) for w in dp[1:]]
        self.w_pi = [layout.actor_block(i) for i in range(len(dp) - 1)]
        self.g_pi = [layout.actor_block(i, grad=True) for i in range(len(dp) - 1)]
        self.heads = [layout.head_block(j) for j in (0, 1)]
        self.g_heads = [layout.head_block(j, grad=True) for j in (0, 1)]
        self.mean, self.log_std_raw = buf(2 * b, a), buf(2 * b, a)
        self.noise = buf(2 * b, a)
        self.d_mean, self.d_log_std = buf(b, a), buf(b, a)
        self.d_h_pi = [buf(b, w) for w in dp[1:]]

        # critics: members 0..n-1 (targets) read (next_obs, next_action), n..2n-1 (online) read (obs, action);
        # then the online ones again on (obs, actor action) after their step
        dq = layout.dims_qf
        self.x_q = _with_ones(2 * n, b, dq[0] + 1, like=like)
        self.pre_q = [buf(2 * n, b, w) for w in dq[1:-1]]
        self.h_q = [_with_ones(2 * n, b, w + 1, like=like) for w in dq[1:-1]]
        self.q_out = buf(2 * n, b, 1)
        self.x_qpi = _with_ones(n, b, dq[0] + 1, like=like)
        self.pre_qpi = [buf(n, b, w) for w in dq[1:-1]]
        self.h_qpi = [_with_ones(n, b, w + 1, like=like) for w in dq[1:-1]]
        self.q_pi = buf(n, b, 1)
        self.w_q_all = [layout.critic_block(i, 0, 2 * n) for i in range(len(dq) - 1)]
        self.w_q = [layout.critic_block(i, n, n) for i in range(len(dq) - 1)]
        self.g_q = [layout.critic_block(i, n, n, grad=True) for i in range(len(dq) - 1)]
        self.d_q = buf(n, b, 1)
        self.d_h_q = [buf(n, b, w) for w in dq[1:-1]]
        self.d_qpi = buf(n, b, 1)
        self.d_h_qpi = [buf(n, b, w) for w in dq[1:-1]]
        self.d_act = buf(n, b, a)

    @staticmethod
    def _forward(x: th.Tensor, weights: list[th.Tensor], pre: list[th.Tensor], hidden: list[th.Tensor],
                 out: th.Tensor | None, mm=th.mm) -> None:  # fmt: skip
        """Hidden layers (matmul into ``pre``, ReLU into ``hidden`` past its ones column), then the output
        layer into ``out`` (when given)."""
        for w, p, h in zip(weights, pre, hidden, strict=False):
            mm(x, w, out=p)
            th.clamp_min(p, 0.0, out=h[..., :-1])
            x = h
        if out is not None:
            mm(x, weights[-1], out=out)

    def _backward(self, d_out: th.Tensor, weights: list[th.Tensor], inputs: list[th.Tensor], d_h: list[th.Tensor],
                  grads: list[th.Tensor] | None, mm) -> th.Tensor:  # fmt: skip
        """Backward from the output gradient ``d_out`` through ``weights`` (``inputs[i]`` is layer ``i``'s input,
        ones column included); weight gradients into ``grads`` if given. Returns the gradient of the first
        layer's output (pre-activation) ``d_h[0]``."""
        grad = d_out
        for i in range(len(weights) - 1, -1, -1):
            x = inputs[i]
            if grads is not None:
                mm(x.transpose(-2, -1), grad, out=grads[i])
            if i == 0:
                break
            w = weights[i][..., :-1, :]  # drop the bias row
            nxt = mm(grad, w.transpose(-2, -1), out=d_h[i - 1])
            grad = th.ops.aten.threshold_backward.grad_input(nxt, x[..., :-1], 0.0, grad_input=nxt)
        return grad

    def __call__(self, obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, rewards: th.Tensor,
                 not_done_discount: th.Tensor, log_ent_coef: th.Tensor | None, ent_coef_fixed: th.Tensor | None,
                 target_entropy: float, ent_coef_grad: th.Tensor | None, ent_coef_step, critic_step, actor_step,
                 losses: th.Tensor) -> None:  # fmt: skip
        """One gradient step; adds (ent_coef, ent_coef_loss, critic_loss, actor_loss) to ``losses``."""
        lay, b, n, d = self.layout, self.batch_size, self.layout.n_critics, self.layout.obs_dim
        inv_b = 1.0 / b

        # actor on [obs; next_obs], the squashed Gaussian sample u = mean + std * eps (SB3 draws obs's eps first)
        self.x_pi[:b, :d].copy_(obs)
        self.x_pi[b:, :d].copy_(next_obs)
        self._forward(self.x_pi, self.w_pi, self.pre_pi, self.h_pi, None)
        h_last = self.h_pi[-1]
        th.mm(h_last, self.heads[0], out=self.mean)
        th.mm(h_last, self.heads[1], out=self.log_std_raw)
        log_std = self.log_std_raw.clamp(self.log_std_min, self.log_std_max)
        std = log_std.exp()
        eps = self.noise
        eps[:b].normal_()
        eps[b:].normal_()
        u = th.addcmul(self.mean, eps, std)
        act = th.tanh(u)
        one_m_a2 = 1.0 - act.square()
        # log N(u; mean, std) - sum log(1 - tanh(u)^2 + epsilon), per sample
        log_prob = (eps.square().mul_(-0.5).sub_(log_std).sub_(_HALF_LOG_2PI)
                    .sub_(th.log(one_m_a2 + self.epsilon))).sum(1)  # fmt: skip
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
        losses[0].add_(ent_coef[0] if ent_coef.dim() else ent_coef)

        # critics: y = r + (1 - done) gamma (min_k Q_target_k(s', a') - alpha log_prob(a' | s'))
        x_q = self.x_q
        x_q[:n, :, :d] = next_obs
        x_q[:n, :, d:-1] = act[b:]
        x_q[n:, :, :d] = obs
        x_q[n:, :, d:-1] = actions
        self._forward(x_q, self.w_q_all, self.pre_q, self.h_q, self.q_out, mm=th.bmm)
        q_next = self.q_out[:n, :, 0].amin(0) if n > 1 else self.q_out[0, :, 0]
        target = th.addcmul(rewards, not_done_discount, q_next.sub_(log_prob_next * ent_coef))
        # L_Q = 0.5 sum_k mean((Q_k - y)^2): dL/dQ_k = (Q_k - y) / B
        q_err = self.q_out[n:, :, 0] - target
        th.mul(q_err, inv_b, out=self.d_q[..., 0])
        losses[2].add_(q_err.square().sum(), alpha=0.5 * inv_b)
        inputs = [x_q[n:]] + [h[n:] for h in self.h_q]
        self._backward(self.d_q, self.w_q, inputs, self.d_h_q, self.g_q, mm=th.bmm)
        critic_step()

        # actor: L = mean(alpha log_prob(a | s) - min_k Q_k(s, a)), a = tanh(mean + std eps), the critics updated
        a_pi = act[:b]
        x_qpi = self.x_qpi
        x_qpi[:, :, :d] = obs
        x_qpi[:, :, d:-1] = a_pi
        self._forward(x_qpi, self.w_q, self.pre_qpi, self.h_qpi, self.q_pi, mm=th.bmm)
        q_pi = self.q_pi[..., 0]
        if n > 1:
            q_min, k_min = q_pi.min(0)
            self.d_qpi.zero_()
            self.d_qpi[..., 0].scatter_(0, k_min[None], -inv_b)
        else:
            q_min = q_pi[0]
            self.d_qpi.fill_(-inv_b)
        losses[3].add_((log_prob_pi * ent_coef).sub_(q_min).sum(), alpha=inv_b)
        # dL/da through the critics (their weights are not trained by this loss: no weight gradients)
        d_h1 = self._backward(self.d_qpi, self.w_q, [x_qpi, *self.h_qpi], self.d_h_qpi, None, mm=th.bmm)
        th.bmm(d_h1, self.w_q[0][:, d:-1, :].transpose(1, 2), out=self.d_act)
        d_a = self.d_act.sum(0) if n > 1 else self.d_act[0]
        # dL/du = dL/da (1 - a^2) + (alpha / B) 2 a (1 - a^2) / (1 - a^2 + epsilon) (the squash correction)
        om = one_m_a2[:b]
        g_u = (a_pi * om).div_(om + self.epsilon).mul_(ent_coef * (2.0 * inv_b)).addcmul_(d_a, om)
        # the Gaussian term's gradient w.r.t. mean is zero and w.r.t. log std -alpha / B; u = mean + exp(ls) eps
        self.d_mean.copy_(g_u)
        inside = (log_std[:b] == self.log_std_raw[:b])  # clamp passes the gradient only inside its bounds
        th.mul(g_u.mul_(eps[:b]).mul_(std[:b]).sub_(ent_coef * inv_b), inside, out=self.d_log_std)
        h_obs = self.h_pi[-1][:b]
        th.mm(h_obs.T, self.d_mean, out=self.g_heads[0])
        th.mm(h_obs.T, self.d_log_std, out=self.g_heads[1])
        d_h = self.d_h_pi[-1]
        th.mm(self.d_mean, self.heads[0][:-1].T, out=d_h)
        d_h.addmm_(self.d_log_std, self.heads[1][:-1].T)
        th.ops.aten.threshold_backward.grad_input(d_h, h_obs[:, :-1], 0.0, grad_input=d_h)
        inputs = [self.x_pi[:b]] + [h[:b] for h in self.h_pi[:-1]]
        self._backward(d_h, self.w_pi, inputs, self.d_h_pi, self.g_pi, mm=th.mm)
        actor_step()
