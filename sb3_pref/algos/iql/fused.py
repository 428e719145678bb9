"""IQL's hand-written fused training step: the networks in one buffer and their update without autograd.

``IQL.losses`` (iql.py) is the specification: ``FusedUpdate`` computes the same three losses and their gradients
in closed form, and ``direct_adam_step`` is ``optimizer.step`` of a fused Adam without its Python bookkeeping.
tests/test_iql.py::test_fused_update_matches_autograd_losses (and, in bf16,
tests/test_precision.py::test_fused_bf16_update_matches_autograd_bf16_and_is_close_to_fp32) hold the fused
update to autograd on ``IQL.losses``; tests/test_iql.py::test_direct_adam_step_equals_optimizer_step holds the
direct step to ``optimizer.step``. docs/iql.md explains why (speed) and how.

- ``FusedLayout``: where ``IQLPolicy`` keeps its parameters when its networks can be fused (ReLU, one
  ``net_arch``): six same-shape MLPs and the actor's log std in one flat buffer, the networks' parameters views
  of it.
- ``FusedUpdate``: two batched forwards, the loss gradients written out, one batched backward into the
  layout's gradient buffer. Its matmuls are bound once to a GEMM route (sb3_pref/gemm.py: ``gemm=``, else
  ``SB3_PREF_GEMM``); the ``"mkl"`` route is the plain ``torch.bmm`` calls, bit for bit.
- ``direct_adam_step``: one ``torch._fused_adam_`` call per parameter group.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable

import torch as th
import torch.optim.optimizer as _optim
from torch import nn

from sb3_pref.gemm import bind_bmm, resolve_gemm

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)  # the Gaussian's log normaliser, as in GaussianActor.log_prob

# Parameters of the fused layout are strided views (a critic's output weights skip padding rows), so autograd's
# once-per-process note that their .grad layout "may impair performance" is expected; it is only a hint.
warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout contract")


# ---------------------------------------------------------------------- the layout
def _bind_(param: nn.Parameter, view: th.Tensor, grad_view: th.Tensor | None) -> None:
    """Copy ``param`` into ``view`` and make it (and its ``.grad``) a view of the shared buffers."""
    view.copy_(param.data)
    param.data = view
    if grad_view is not None:
        param.grad = grad_view


# Members of the fused buffer, in this order so that each forward is one evenly strided run of members: the
# no-grad forward takes members 0-2 (target critics on (s, a), V on s'), the gradient forward members 2-5
# (V on s, critics on (s, a), actor mean on s). Optimizer groups: critic + value = members 2-4, actor = 5 +
# log std; the target update is members 0-1 <- members 3-4.
TARGET_Q, VALUE, ONLINE_Q, ACTOR = 0, 2, 3, 5
N_MEMBERS = 6


class FusedLayout:
    """Six same-shape MLPs (target Q1, Q2, V, Q1, Q2, actor mean) and the log std in one buffer.

    Every member has layers ``pairwise([obs + act, *hidden, act])`` and takes ``member_size`` floats. A hidden
    layer is stored as its weight ``(in, out)`` with its bias as one more row, ``(in + 1, out)``; the output
    layer transposed, ``(out, in + 1)`` (bias as the last column), so its forward ``W^T h^T`` is a wide matmul
    instead of a 4-column one. Inputs then carry a column of ones and the bias is part of every matmul.
    V and the actor keep their action-input weights at zero, V and the critics their outputs past the first
    (zero gradients keep them there). ``data`` and ``grad`` share the layout; the networks' parameters (and
    their ``.grad``) are views of them. ``log_std_bounds`` is the actor's clamp on its log std (the policy's).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: list[int],
        device: th.device,
        dtype: th.dtype,
        log_std_bounds: tuple[float, float],
    ):
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.log_std_bounds = log_std_bounds
        self.dims = [obs_dim + act_dim, *hidden, act_dim]
        self.offsets: list[int] = []
        size = 0
        for d_in, d_out in itertools.pairwise(self.dims):
            self.offsets.append(size)
            size += (d_in + 1) * d_out
        self.member_size = size
        self.data = th.zeros(N_MEMBERS * size + act_dim, device=device, dtype=dtype)
        self.grad = th.zeros_like(self.data)

    def members(self, first: int, n: int, grad: bool = False) -> th.Tensor:
        """Members ``first .. first + n - 1`` as one flat slice."""
        return (self.grad if grad else self.data)[first * self.member_size : (first + n) * self.member_size]

    def log_std(self, grad: bool = False) -> th.Tensor:
        return (self.grad if grad else self.data)[N_MEMBERS * self.member_size :]

    def stacked(
        self, first: int, n: int, grad: bool = False, out_rows: int | None = None, source: th.Tensor | None = None
    ) -> list[th.Tensor]:
        """Per layer, ``n`` consecutive members: hidden layers ``(n, in + 1, out)``, the output layer
        ``(n, out, in + 1)`` (its first ``out_rows`` outputs if given). ``source`` is a buffer laid out like
        ``data`` to take the views of instead (a bf16 copy of the weights)."""
        buf = source if source is not None else (self.grad if grad else self.data)
        base, last = first * self.member_size, len(self.offsets) - 1
        layers = []
        for i, (off, (d_in, d_out)) in enumerate(zip(self.offsets, itertools.pairwise(self.dims), strict=True)):
            if i < last:
                layers.append(buf.as_strided((n, d_in + 1, d_out), (self.member_size, d_out, 1), base + off))
            else:
                rows = d_out if out_rows is None else out_rows
                layers.append(buf.as_strided((n, rows, d_in + 1), (self.member_size, d_in + 1, 1), base + off))
        return layers

    def _param_views(self, first: int, n: int, grad: bool, in_first: int, out_last: int) -> list[tuple[th.Tensor, th.Tensor]]:
        """Per layer ``(W (n, in, out), b (n, out))`` views, the first layer reading ``in_first`` inputs and the
        last one giving ``out_last`` outputs."""
        layers = self.stacked(first, n, grad)
        views = []
        for i, (layer, d_in) in enumerate(zip(layers, self.dims[:-1], strict=True)):
            rows = in_first if i == 0 else d_in
            if i < len(layers) - 1:
                views.append((layer[:, :rows, :], layer[:, d_in, :]))
            else:
                views.append((layer[:, :out_last, :rows].transpose(1, 2), layer[:, :out_last, d_in]))
        return views

    def bind_linear_(self, member: int, layers: list[nn.Linear]) -> None:
        """Make a stack of ``nn.Linear`` (the first one reading the observation only) a view of ``member``."""
        out = layers[-1].out_features
        data = self._param_views(member, 1, False, self.obs_dim, out)
        grad = self._param_views(member, 1, True, self.obs_dim, out)
        for lin, (w, b), (g_w, g_b) in zip(layers, data, grad, strict=True):
            _bind_(lin.weight, w[0].T, g_w[0].T)
            _bind_(lin.bias, b[0], g_b[0])

    def bind_batched_(self, first: int, net: nn.Module, with_grad: bool = True) -> None:
        """Make a ``BatchedMLP`` (policies.py) with one output a view of members ``first, first + 1, ...``."""
        data = self._param_views(first, net.n_members, False, self.dims[0], 1)
        grad = self._param_views(first, net.n_members, True, self.dims[0], 1)
        for (w, b), (g_w, g_b), p_w, p_b in zip(data, grad, net.weights, net.biases, strict=True):
            _bind_(p_w, w, g_w if with_grad else None)
            _bind_(p_b, b[:, None, :], g_b[:, None, :] if with_grad else None)

    def bind_log_std_(self, param: nn.Parameter) -> None:
        """Make the actor's log std (and its ``.grad``) a view of the end of the buffer."""
        _bind_(param, self.log_std(), self.log_std(grad=True))


# ---------------------------------------------------------------------- the update
class FusedUpdate:
    """IQL's losses and their gradients written out by hand over an ``IQLPolicy.fused_`` layout, without autograd.

    Two batched forwards (target Q1, Q2 and V(s') without gradients; V(s), Q1, Q2 and the actor mean with
    them), the loss gradients in closed form, and one batched backward whose weight gradients are written
    straight into the layout's gradient buffer (overwritten, so no ``zero_grad``). Every buffer and view is
    made once, for ``batch_size``. Computes the losses and gradients of ``IQL.losses`` + ``backward``.
    """

    def __init__(
        self,
        layout: FusedLayout,
        batch_size: int,
        gamma: float,
        expectile: float,
        beta: float,
        max_exp_adv: float,
        precision: str = "fp32",
        gemm: str | None = None,
    ) -> None:
        self.batch_size, self.gamma, self.expectile = batch_size, gamma, expectile
        self.beta, self.max_exp_adv, self.precision = beta, max_exp_adv, precision
        d, n, b = layout.obs_dim, ACTOR - VALUE + 1, batch_size
        data, dims = layout.data, layout.dims
        # bf16: the hidden layers' matmuls read a bf16 copy of the weights (refreshed every step) and bf16
        # activations; the output layer, its input, the losses and every gradient written to the layout stay fp32
        self._w_low = th.empty_like(data, dtype=th.bfloat16) if precision == "bf16" else None
        low = data.dtype if self._w_low is None else th.bfloat16
        # the library that runs the matmuls (sb3_pref/gemm.py); bf16 and GPU tensors always take torch's own
        self.gemm = resolve_gemm(gemm, data.device, low)
        n_hidden = len(dims) - 2

        def buf(*shape: int, dtype: th.dtype = data.dtype) -> th.Tensor:
            return th.zeros(shape, device=data.device, dtype=dtype)

        def with_ones(members: int, width: int, dtype: th.dtype) -> th.Tensor:
            x = buf(members, b, width + 1, dtype=dtype)
            x[..., width] = 1.0  # the bias input
            return x

        # activations with their column of ones: [input, hidden 1, ...]; V and the actor read (s, 0)
        act_dtypes = [low if i < n_hidden else data.dtype for i in range(len(dims) - 1)]
        self.acts_no_grad = [with_ones(3, w, dt) for w, dt in zip(dims[:-1], act_dtypes, strict=True)]
        self.acts = [with_ones(n, w, dt) for w, dt in zip(dims[:-1], act_dtypes, strict=True)]
        x_ng, x = self.acts_no_grad[0], self.acts[0]
        self._sa_no_grad, self._next_s, self._sa, self._s = x_ng[:2, :, :-1], x_ng[2, :, :d], x[1:3, :, :-1], x[::3, :, :d]
        self.out_no_grad = buf(3, 1, b)  # transposed outputs (members, outputs, batch)
        self.out = buf(n, layout.act_dim, b)
        self.d_out = buf(n, layout.act_dim, b)  # V's and the critics' unused rows stay zero
        # gradient w.r.t. each hidden layer's output; the last one comes from the fp32 output layer
        self.d_h = [buf(n, b, w, dtype=act_dtypes[i + 1]) for i, w in enumerate(dims[1:-1])]
        no_grad_weights = self._weights(layout, TARGET_Q, 3, out_rows=1)
        self._fwd_no_grad = self._forward_plan(self.gemm, no_grad_weights, self.acts_no_grad, self.out_no_grad)
        self._fwd = self._forward_plan(self.gemm, self._weights(layout, VALUE, n), self.acts, self.out)
        # backward, last layer first: (source and low-precision copy of the incoming gradient or None, weight-gradient
        # product, weight grad, its contiguous buffer, input-gradient product or None, d_h, ReLU mask of the input)
        weights, grads = self._weights(layout, VALUE, n), layout.stacked(VALUE, n, grad=True)
        self._bwd = []
        grad = self.d_out
        for i in range(len(weights) - 1, -1, -1):
            last, width = i == len(weights) - 1, dims[i]
            x, w = self.acts[i], weights[i][..., :width] if last else weights[i][:, :width, :].transpose(1, 2)
            # the weight gradient goes through a contiguous buffer (bmm writing a strided view loops over members)
            g_tmp = buf(*grads[i].shape, dtype=w.dtype)
            d_h = self.d_h[i - 1] if i else None
            incoming = self.d_h[i] if not last else None
            grad_low = buf(*incoming.shape, dtype=low) if incoming is not None and incoming.dtype != low else None
            copy = (grad, grad_low) if grad_low is not None else None
            grad = grad_low if grad_low is not None else grad
            if last:  # the transposed output layer
                w_grad = bind_bmm(self.gemm, grad, x, g_tmp)
                in_grad = bind_bmm(self.gemm, grad.transpose(1, 2), w, d_h) if d_h is not None else None
            else:
                w_grad = bind_bmm(self.gemm, x.transpose(1, 2), grad, g_tmp)
                in_grad = bind_bmm(self.gemm, grad, w, d_h) if d_h is not None else None
            self._bwd.append((copy, w_grad, grads[i], g_tmp, in_grad, d_h, x[..., :width]))
            grad = d_h
        # views of the outputs and output gradients used by the losses
        o, o_ng, g = self.out, self.out_no_grad, self.d_out
        self.v, self.q, self.pre_mean = o[0, 0], o[1:3, 0], o[-1]
        self.target_q1, self.target_q2, self.next_v = o_ng[0, 0], o_ng[1, 0], o_ng[2, 0]
        self.d_v, self.d_q, self.d_pre_mean = g[0, 0], g[1:3, 0], g[-1]
        self.log_std, self.log_std_grad = layout.log_std(), layout.log_std(grad=True)
        self.log_std_bounds = layout.log_std_bounds
        self._data = data

    def _weights(self, layout: FusedLayout, first: int, n: int, out_rows: int | None = None) -> list[th.Tensor]:
        """Per-layer weight views: the hidden layers from the bf16 copy (if any), the output layer in fp32."""
        full = layout.stacked(first, n, out_rows=out_rows)
        if self._w_low is None:
            return full
        return [*layout.stacked(first, n, out_rows=out_rows, source=self._w_low)[:-1], full[-1]]

    @staticmethod
    def _forward_plan(gemm: str, layers: list[th.Tensor], acts: list[th.Tensor], out: th.Tensor) -> list[tuple]:
        # A hidden layer's matmul writes a contiguous buffer and its ReLU writes the next input (which skips the
        # ones column): bmm into a strided output falls back to one gemm per member, which scales worse with threads.
        plan = []
        for i, w in enumerate(layers[:-1]):
            relu_out = acts[i + 1][..., :-1]
            h = relu_out.new_empty(relu_out.shape, dtype=w.dtype)
            plan.append((bind_bmm(gemm, acts[i], w, h), h, relu_out))
        return [*plan, (bind_bmm(gemm, layers[-1], acts[-1].transpose(1, 2), out), out, None)]

    @staticmethod
    def _forward(plan: list[tuple]) -> None:
        for matmul, out, relu_out in plan:
            matmul()
            if relu_out is None:
                continue
            if relu_out.dtype == out.dtype:
                th.clamp_min(out, 0.0, out=relu_out)  # the ones column stays 1
            else:  # bf16 matmul, fp32 input of the output layer
                relu_out.copy_(out.clamp_min_(0.0))

    def __call__(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        obs_actions: th.Tensor,
        next_obs: th.Tensor,
        rewards: th.Tensor,
        not_done: th.Tensor,
        loss_sums: th.Tensor,
    ) -> None:
        """Write the gradients of one batch into the layout's ``grad``; add the three losses to ``loss_sums``."""
        inv_b, e = 1.0 / self.batch_size, self.expectile
        if self._w_low is not None:
            self._w_low.copy_(self._data)
        self._sa_no_grad.copy_(obs_actions)
        self._next_s.copy_(next_obs)
        self._sa.copy_(obs_actions)
        self._s.copy_(obs)
        self._forward(self._fwd_no_grad)
        self._forward(self._fwd)

        # L_V = mean(|expectile - 1(adv < 0)| adv^2), adv = min_i Q_target_i(s, a) - V(s)
        adv = th.minimum(self.target_q1, self.target_q2).sub_(self.v)
        w_adv = adv.clamp(max=0.0).mul_(1.0 - 2.0 * e).add_(adv, alpha=e)
        th.mul(w_adv, -2.0 * inv_b, out=self.d_v)
        loss_sums[0].add_(th.dot(w_adv, adv), alpha=inv_b)

        # L_Q = mean over both critics of (Q_i(s, a) - r - gamma (1 - terminal) V(s'))^2
        q_err = self.q - th.addcmul(rewards, not_done, self.next_v, value=self.gamma)
        th.mul(q_err, inv_b, out=self.d_q)
        loss_sums[1].add_(th.dot(q_err.view(-1), q_err.view(-1)), alpha=0.5 * inv_b)

        # L_pi = -mean(w log N(a; tanh(f(s)), std)), w = min(exp(beta adv), max_exp_adv); (act, batch) layout
        ew = th.exp(adv.mul_(self.beta)).clamp_(max=self.max_exp_adv)
        mean = th.tanh(self.pre_mean)
        log_std = self.log_std.clamp(*self.log_std_bounds)
        inv_std = th.exp(-log_std)[:, None]
        z = (actions.T - mean).mul_(inv_std)
        ew_z2 = th.mv(z.square(), ew)  # sum_b w_b z_bj^2
        ew_sum = ew.sum()
        # -log N(a; m, std) = 0.5 z^2 + log std + log(2 pi) / 2, summed over action dimensions
        nll_const = log_std.sum().add_(_HALF_LOG_2PI * len(log_std))
        loss_sums[2].add_(ew_z2.sum().mul_(0.5).add_(nll_const.mul_(ew_sum)), alpha=inv_b)
        # dL/d tanh-input = -(w / B) z / std (1 - mean^2)
        th.mul(z.mul_(inv_std).mul_(ew), mean.square_().sub_(1.0), out=self.d_pre_mean).mul_(inv_b)
        # dL/d log_std_j = -(1 / B) sum_b w_b (z_bj^2 - 1), zero where the clamp is active
        th.mul(ew_z2.sub_(ew_sum), -inv_b, out=self.log_std_grad).mul_(log_std == self.log_std)

        # backward through the gradient members; bias gradients come with the weights (the ones column)
        for copy, w_grad, g_w, g_tmp, in_grad, d_h, mask in self._bwd:
            if copy is not None:  # bf16: the fp32 gradient from the output layer, rounded for the bf16 matmuls
                copy[1].copy_(copy[0])
            w_grad()
            if in_grad is not None:
                in_grad()
            g_w.copy_(g_tmp)
            if d_h is not None:
                th.ops.aten.threshold_backward.grad_input(d_h, mask, 0.0, grad_input=d_h)


# ---------------------------------------------------------------------- the optimizer step
def direct_adam_step(optimizer: th.optim.Optimizer) -> Callable[[], None] | None:
    """``optimizer.step`` as a direct ``torch._fused_adam_`` call per group for a fused ``Adam``, ``None`` while its
    state is not created yet (before the first step), ``optimizer.step`` itself for any other optimizer. Same
    arithmetic on the optimizer's own state tensors, without ``Optimizer.step``'s Python bookkeeping."""
    d = optimizer.defaults
    plain = (
        type(optimizer) is th.optim.Adam and d.get("fused") and not d.get("amsgrad") and not d.get("maximize")
        and not d.get("capturable") and not d.get("differentiable") and not d.get("decoupled_weight_decay")
        and not optimizer._optimizer_step_pre_hooks and not optimizer._optimizer_step_post_hooks
        and not _optim._global_optimizer_pre_hooks and not _optim._global_optimizer_post_hooks
    )  # fmt: skip
    if not plain:
        return optimizer.step
    groups = []
    for group in optimizer.param_groups:
        params = [p for p in group["params"] if p.grad is not None]
        states = [optimizer.state.get(p, {}) for p in params]
        if not all("step" in st for st in states):
            return None
        groups.append((group, params, [p.grad for p in params], [st["exp_avg"] for st in states],
                       [st["exp_avg_sq"] for st in states], [st["step"] for st in states]))  # fmt: skip

    def step() -> None:
        for group, params, grads, exp_avgs, exp_avg_sqs, steps in groups:
            th._foreach_add_(steps, 1)
            beta1, beta2 = group["betas"]
            th._fused_adam_(
                params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"], beta1=beta1,
                beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                grad_scale=None, found_inf=None,
            )  # fmt: skip

    return step
