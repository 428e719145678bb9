"""The MR ensemble's training step written out by hand: the forward, the Bradley-Terry loss and its gradient, and the
backward of an ``EnsembleMLP`` over preallocated buffers, without autograd.

The readable step in ``RewardEnsemble.fit`` (ensemble.py: ``net(x)``, segment sums, ``preference_loss``,
``backward``) is the specification; ``FusedRewardStep`` computes the same losses and writes the same gradients
into the parameters' ``.grad`` (tests/test_gemm_routes.py holds it to autograd). Its matrix products take a GEMM
route of sb3_pref/gemm.py. What it saves is the work around the matmuls: autograd's graph, the per-step
allocations of every activation and gradient, the broadcast bias gradient reductions it sets up, and the
elementwise passes of the loss's backward over (members, rows) tensors.

In bf16 (``precision="bf16"``) it rounds where the readable step does under autocast: the hidden layers' products,
biases, ReLUs and their gradients in bf16 (from a bf16 copy of the weights, refreshed every step), the output layer,
the loss and every ``.grad`` in fp32. It then agrees with the autograd bf16 step to bf16 rounding, not bit for bit
(tests/test_precision.py).
"""

from __future__ import annotations

import torch

from sb3_pref.gemm import bind_bmm, resolve_gemm
from sb3_pref.reward.networks import LINEAR_EPS, EnsembleMLP, preference_loss

_BCE_EPS = 1e-12  # torch's binary_cross_entropy backward divides by max(p (1 - p), 1e-12)


class FusedRewardStep:
    """Losses and gradients of one batch of pairs for every member of ``net``, written into the parameters' ``.grad``.

    :param net: the ensemble (fp32, hidden ReLU layers, one output).
    :param length: segment length L (every pair's two segments have L steps).
    :param gemm: a route of sb3_pref/gemm.py, ``None`` for ``SB3_PREF_GEMM`` (fp32; bf16 takes torch's ``mkl``).
    :param precision: ``"fp32"`` or ``"bf16"`` (the hidden layers in bf16, as under autocast; the feature table is
        then bf16 too).
    Call with the feature table ``(U, F)``, the batch's rows into it ``(E, B, 2, L)`` and the labels ``(E, B)``;
    returns the per-pair losses ``(E, B)`` and the segment returns ``(E, B, 2)`` (views of internal buffers,
    overwritten by the next call).
    """

    def __init__(self, net: EnsembleMLP, length: int, gemm: str | None = None, precision: str = "fp32"):
        weight = net.layers[0].weight
        if weight.dtype != torch.float32:
            raise ValueError(f"the fused reward step keeps fp32 weights, got weights of {weight.dtype}")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"the fused reward step runs in fp32 or bf16, got precision {precision!r}")
        self.net, self.kind, self.length = net, net.kind, length
        self.low = torch.bfloat16 if precision == "bf16" else torch.float32
        self.gemm = resolve_gemm(gemm, weight.device) if precision == "fp32" else "mkl"
        for p in net.parameters():
            p.grad = torch.zeros_like(p, memory_format=torch.contiguous_format)
        self._plans: dict[int, dict] = {}

    def _plan(self, n_pairs: int) -> dict:
        """Buffers and bound products for a batch of ``n_pairs`` pairs (made once per batch size)."""
        plan = self._plans.get(n_pairs)
        if plan is not None:
            return plan
        layers, route = list(self.net.layers), self.gemm
        e, rows, dev = self.net.n_members, n_pairs * 2 * self.length, layers[0].weight.device
        low = self.low

        def buf(*shape: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
            return torch.zeros(shape, device=dev, dtype=dtype)

        weights = [layer.weight.detach() for layer in layers]  # views of the parameters Adam updates in place
        biases = [layer.bias.detach() for layer in layers]
        if low != torch.float32:  # bf16: the hidden layers read copies, refreshed at every call
            weights[:-1] = [w.to(low) for w in weights[:-1]]
            biases[:-1] = [b.to(low) for b in biases[:-1]]
        x = buf(e, rows, layers[0].in_features, dtype=low)
        acts = [x] + [buf(e, rows, layer.out_features, dtype=low) for layer in layers[:-1]]  # inputs of each layer
        last = acts[-1] if low == torch.float32 else buf(*acts[-1].shape)  # the output layer's fp32 input
        y = buf(e, rows, 1)
        d_hidden = [buf(e, rows, layer.out_features, dtype=low) for layer in layers[:-1]]
        d_last = d_hidden[-1] if low == torch.float32 else buf(*d_hidden[-1].shape)  # fp32, rounded to bf16 after
        w_grad_low = [layers[i].weight.grad if low == torch.float32 else buf(*weights[i].shape, dtype=low)
                      for i in range(len(layers) - 1)]  # fmt: skip
        d_y = buf(e, rows, 1)
        forward = [bind_bmm(route, a, w, h) for a, w, h in zip(acts[:-1], weights[:-1], acts[1:], strict=True)]
        # backward, last hidden layer first: weight gradient, then input gradient (none for the input layer)
        w_grads, in_grads = [], []
        for i in range(len(layers) - 2, -1, -1):
            w_grads.append(bind_bmm(route, acts[i].transpose(1, 2), d_hidden[i], w_grad_low[i]))
            in_grads.append(bind_bmm(route, d_hidden[i], weights[i].transpose(1, 2), d_hidden[i - 1]) if i else None)
        plan = {"x": x, "acts": acts, "last": last, "y": y, "d_hidden": d_hidden, "d_last": d_last, "d_y": d_y,
                "forward": forward, "w_grads": w_grads, "in_grads": in_grads, "w_grad_low": w_grad_low,
                "weights": weights, "biases": biases, "ret": buf(e, n_pairs, 2), "d_ret": buf(e, n_pairs, 2)}  # fmt: skip
        self._plans[n_pairs] = plan
        return plan

    def __call__(self, feats: torch.Tensor, batch_rows: torch.Tensor, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        e, b = batch_rows.shape[:2]
        p = self._plan(b)
        layers, acts, d_hidden, w, bias = self.net.layers, p["acts"], p["d_hidden"], p["weights"], p["biases"]
        bf16 = self.low != torch.float32
        if bf16:  # the hidden layers' bf16 copies of this step's weights
            for i in range(len(layers) - 1):
                w[i].copy_(layers[i].weight.detach())
                bias[i].copy_(layers[i].bias.detach())
        torch.index_select(feats, 0, batch_rows.reshape(-1), out=p["x"].view(e * b * 2 * self.length, -1))

        # forward: hidden layers through the route (bias added, ReLU in place), the output layer (one column) in torch,
        # as matrix-vector products
        for i, matmul in enumerate(p["forward"]):
            h = acts[i + 1]
            if self.gemm == "mkl":
                torch.baddbmm(bias[i], acts[i], w[i], out=h)
            else:
                matmul()
                h.add_(bias[i])
            h.clamp_min_(0.0)
        out, last = layers[-1], p["last"]
        if bf16:
            last.copy_(acts[-1])
        y = p["y"]
        for k in range(e):  # one matrix-vector product a member: MKL's bmm with one column is 5-10x slower
            torch.addmv(bias[-1][k, 0], last[k], w[-1][k, :, 0], out=y[k, :, 0])
        t = y.view(e, b, 2, self.length).tanh_()  # tanh(y), in place: the output activation's derivative needs t only
        ret = torch.sum(t, -1, out=p["ret"])
        if self.kind == "linear":
            ret.add_(float(self.length))  # r = 1 + tanh summed over L steps
        ret_1, ret_2 = ret[..., 0], ret[..., 1]
        losses = preference_loss(ret_1, ret_2, mu, self.kind)

        # d(mean_b loss) / d ret, per member (the members' losses are summed, so each gets its own mean's gradient)
        d_ret = p["d_ret"]
        if self.kind == "exp":
            g = torch.sigmoid(ret_2 - ret_1).sub_(mu).div_(b)
            d_ret[..., 1].copy_(g)
            torch.neg(g, out=d_ret[..., 0])
        else:
            s = ret_1 + ret_2 + LINEAR_EPS
            prob = ret_2 / s
            inside = (prob >= 0.0) & (prob <= 1.0)  # clamp(0, 1)'s gradient
            g = (prob - mu).div_(torch.clamp_min(prob * (1.0 - prob), _BCE_EPS)).mul_(inside).div_(b * s * s)
            torch.mul(g, s - ret_2, out=d_ret[..., 1])
            torch.mul(g, ret_2, out=d_ret[..., 0]).neg_()
        # d y = d ret (broadcast over the L steps) * (1 - tanh^2)
        d_y = p["d_y"].view(e, b, 2, self.length)
        torch.mul(t, t, out=d_y).sub_(1.0).mul_(d_ret[..., None]).neg_()

        # backward: the output layer (one column), then the hidden layers through the route
        d_y = p["d_y"]
        for k in range(e):  # as in the forward: a matrix-vector product a member
            torch.mv(last[k].T, d_y[k, :, 0], out=out.weight.grad[k, :, 0])
        torch.sum(d_y, 1, keepdim=True, out=out.bias.grad)
        torch.mul(d_y, w[-1].transpose(1, 2), out=p["d_last"])  # rank one, (E, N, 1) x (E, 1, H): a broadcast product
        if bf16:  # where autocast's cast back to bf16 rounds the gradient
            d_hidden[-1].copy_(p["d_last"])
        for j, (w_grad, in_grad) in enumerate(zip(p["w_grads"], p["in_grads"], strict=True)):
            i = len(d_hidden) - 1 - j
            d = torch.ops.aten.threshold_backward.grad_input(d_hidden[i], acts[i + 1], 0.0, grad_input=d_hidden[i])
            w_grad()
            if bf16:  # the bf16 products' weight gradient into fp32, the bias gradient summed in fp32
                layers[i].weight.grad.copy_(p["w_grad_low"][i])
                torch.sum(d, 1, keepdim=True, dtype=torch.float32, out=layers[i].bias.grad)
            else:
                torch.sum(d, 1, keepdim=True, out=layers[i].bias.grad)
            if in_grad is not None:
                in_grad()
        return losses, ret
