"""``RewardEnsemble``: N Markovian reward models r(s, a) trained on preferences as one vectorized module.

``kind="exp"`` is the paper's score function (tanh output, P(2 > 1) = sigmoid(R2 - R1)), used 7-strong for
CUDA's uncertainty; ``kind="linear"`` is its reward function (1 + tanh output, P(2 > 1) = R2 / (R1 + R2 + eps)),
used 3-strong for relabeling.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from sklearn.base import BaseEstimator

from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.data.preferences import PreferenceDataset
from sb3_pref.precision import DEFAULT_PRECISION, autocast, check_precision, resolve_precision
from sb3_pref.gemm import check_gemm
from sb3_pref.reward import _common
from sb3_pref.reward.fused import FusedRewardStep
from sb3_pref.reward.networks import KINDS, EnsembleMLP, preference_loss, preference_prob
from sb3_pref.utils import check_array, obs_stats

UPDATES = ("autograd", "fused")
DEFAULT_MEMBERS = {"exp": 7, "linear": 3}  # Table 7: 7 score models on labeled pairs, 3 reward models on augmented


class RewardEnsemble(BaseEstimator):
    """An ensemble of MR reward models (MLP (obs + act) -> 256 -> 256 -> 1, ReLU) trained with the BT loss.

    Members differ by initialisation and by their own shuffle of the pairs each epoch. Each member keeps the
    weights of the epoch with its lowest training loss (the mean BCE over that epoch's batches).

    :param kind: ``"exp"`` (score function, outputs in [-1, 1]) or ``"linear"`` (reward function, in [0, 2]).
    :param n_members: ensemble size; ``None`` picks 7 for exp and 3 for linear.
    :param max_steps: at most this many gradient steps per member: training stops after the first whole epoch
        that reaches it (``n_epochs_`` holds the epochs run). ``None`` runs ``n_epochs``. It gives the
        reward models of different methods the same budget: with ``max_steps=3200``, 200 epochs on 500 labeled
        pairs and 10 on ~10,500 augmented ones.
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``.
    :param normalize_obs: standardise the observations the models see with the per-dimension mean and std of the
        dataset's observations (as LiRE's reward models do); the statistics are fitted in ``fit`` and kept
        (``obs_mean_``, ``obs_std_``), so ``predict`` takes raw observations either way.
    :param predict_batch_size: rows per forward pass in ``predict`` (bounds memory).
    :param precision: ``"fp32"``, ``"bf16"`` (hidden-layer matmuls of training in bf16; weights, Adam, the output
        layer, segment sums and the loss in fp32) or ``"auto"`` (bf16 where the device has fast bf16 matmuls);
        prediction always runs in fp32. The resolved choice is ``precision_``.
    :param update: ``"autograd"`` (the readable step: ``net(x)``, the loss, ``backward``) or ``"fused"`` (the same
        step written out by hand in fused.py, in fp32 or, rounding where autocast does, in bf16). What ran is
        ``update_``.
    :param gemm: the library for the fused step's matmuls: ``"mkl"``, ``"mkl_mm"``, ``"openblas"``, ``"onednn"``,
        ``"per_product"``, ``"auto"``, or ``None`` for the environment variable ``SB3_PREF_GEMM`` (see
        sb3_pref/gemm.py); the route is ``gemm_``.
    :param verbose: 0 silent, 1 a progress bar over epochs (loss and accuracy), 2 also a line every 10 epochs.
    """

    def __init__(
        self,
        kind: str = "exp",
        n_members: int | None = None,
        hidden_sizes: Sequence[int] = (256, 256),
        learning_rate: float = 1e-3,
        batch_size: int = 32,
        n_epochs: int = 200,
        max_steps: int | None = None,
        device: str = "cpu",
        random_state: int | None = None,
        normalize_obs: bool = False,
        predict_batch_size: int = 16384,
        precision: str = DEFAULT_PRECISION,
        update: str = "autograd",
        gemm: str | None = None,
        verbose: int = 0,
    ):
        self.kind = kind
        self.n_members = n_members
        self.hidden_sizes = hidden_sizes
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.n_epochs = n_epochs
        self.max_steps = max_steps
        self.device = device
        self.random_state = random_state
        self.normalize_obs = normalize_obs
        self.predict_batch_size = predict_batch_size
        self.precision = precision
        self.update = update
        self.gemm = gemm
        self.verbose = verbose

    # ------------------------------------------------------------------ fitting
    def _check_params(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        if self.n_members is not None and (int(self.n_members) != self.n_members or self.n_members < 1):
            raise ValueError(f"n_members must be a positive integer or None, got {self.n_members!r}")
        for name in ("batch_size", "n_epochs", "predict_batch_size"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        _common.check_max_steps(self.max_steps)
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate!r}")
        check_precision(self.precision, "precision")
        if self.update not in UPDATES:
            raise ValueError(f"update must be one of {', '.join(UPDATES)}, got {self.update!r}")
        if self.gemm is not None:
            check_gemm(self.gemm, "gemm")
        if not isinstance(self.normalize_obs, (bool, np.bool_)):
            raise ValueError(f"normalize_obs must be true or false, got {self.normalize_obs!r}")

    def _build(self, in_features: int, generator: torch.Generator | None) -> EnsembleMLP:
        n = self.n_members if self.n_members is not None else DEFAULT_MEMBERS[self.kind]
        return EnsembleMLP(int(n), in_features, tuple(self.hidden_sizes), self.kind, generator)

    def fit(self, preferences: PreferenceDataset, val_preferences: PreferenceDataset | None = None) -> RewardEnsemble:
        """Train every member on ``preferences`` (bound to an ``OfflineDataset``); returns ``self``."""
        self._check_params()
        dataset = _common.bound_dataset(preferences, "RewardEnsemble.fit")
        if val_preferences is not None:
            val_ds = _common.bound_dataset(val_preferences, "RewardEnsemble.fit", "val_preferences")
            _common.check_dataset_dims(val_ds, dataset.obs_dim, dataset.act_dim, "RewardEnsemble.fit (val_preferences)")
        mu_np = preferences.mu.astype(np.float32)
        _common.check_labels(mu_np, "RewardEnsemble.fit")

        device = _common.resolve_device(self.device)
        precision = resolve_precision(self.precision, device)
        if self.normalize_obs:
            self.obs_mean_, self.obs_std_ = obs_stats(check_array(dataset.observations, "observations"))
        else:
            self.obs_mean_ = self.obs_std_ = None
        feats, rows = self._pair_table(preferences, device)
        mu = torch.as_tensor(mu_np, device=device)
        val = self._pair_table(val_preferences, device) if val_preferences is not None else None
        val_mu = torch.as_tensor(val_preferences.mu, device=device) if val_preferences is not None else None

        generator = torch.Generator().manual_seed(_common.torch_seed(self.random_state))
        net = self._build(feats.shape[1], generator).to(device)
        n_members, n_pairs, length = net.n_members, rows.shape[0], rows.shape[2]
        # fp32 keeps the single-tensor Adam it always had (bit-identical results); the bf16 path takes the fused
        # kernel, one call instead of ~10 small ops per parameter tensor
        fused_step = FusedRewardStep(net, length, self.gemm, precision) if self.update == "fused" else None
        fused_adam = precision == "bf16" or fused_step is not None
        optimizer = torch.optim.Adam(net.parameters(), lr=self.learning_rate, fused=True if fused_adam else None)
        best_loss = torch.full((n_members,), float("inf"), device=device)
        best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
        best_epoch = np.zeros(n_members, dtype=np.int64)
        n_epochs = _common.capped_epochs(self.n_epochs, self.max_steps, n_pairs, self.batch_size)
        train_loss = np.zeros((n_epochs, n_members))
        val_loss = np.zeros((n_epochs, n_members)) if val is not None else None

        # bf16: gather the batches from a bf16 copy of the features (autocast would cast every batch anyway)
        train_feats = feats.to(torch.bfloat16) if precision == "bf16" else feats
        bar = _common.epoch_bar(n_epochs, f"MR-{self.kind} x {n_members}", self.verbose)
        for epoch in bar:
            # one permutation of the pairs per member, drawn on the CPU generator (device-independent)
            perms = torch.argsort(torch.rand(n_members, n_pairs, generator=generator), dim=1).to(device)
            epoch_loss = torch.zeros(n_members, device=device)
            epoch_correct = torch.zeros(n_members, device=device) if not bar.disable else None
            for lo in range(0, n_pairs, self.batch_size):
                batch = perms[:, lo : lo + self.batch_size]  # (E, B)
                if fused_step is not None:  # the same step by hand (fused.py), gradients written into .grad
                    losses, ret = fused_step(train_feats, rows[batch], mu[batch])
                    optimizer.step()
                    epoch_loss += losses.sum(1)
                    if epoch_correct is not None:
                        epoch_correct += _common.n_ordered(ret[..., 0], ret[..., 1], mu[batch])
                    continue
                x = train_feats[rows[batch].reshape(n_members, -1)]  # (E, B * 2 * L, F)
                with autocast(precision, device):
                    ret = net(x).reshape(n_members, batch.shape[1], 2, length).sum(-1)
                losses = preference_loss(ret[..., 0], ret[..., 1], mu[batch], self.kind)  # (E, B)
                optimizer.zero_grad(set_to_none=True)
                losses.mean(1).sum().backward()  # sum over members: each member gets its own mean-loss gradient
                optimizer.step()
                epoch_loss += losses.detach().sum(1)
                if epoch_correct is not None:
                    epoch_correct += _common.n_ordered(ret[..., 0], ret[..., 1], mu[batch])
            epoch_loss /= n_pairs
            train_loss[epoch] = epoch_loss.cpu().numpy()
            improved = epoch_loss < best_loss
            if bool(improved.any()):
                best_loss = torch.where(improved, epoch_loss, best_loss)
                best_epoch[improved.cpu().numpy()] = epoch
                with torch.no_grad():
                    for k, v in net.state_dict().items():
                        mask = improved.view(-1, *([1] * (v.dim() - 1)))
                        best_state[k] = torch.where(mask, v, best_state[k])
            if val is not None:
                val_loss[epoch] = self._pair_losses(net, *val, val_mu).mean(1).cpu().numpy()
            if epoch_correct is not None:
                val_mean = None if val_loss is None else float(val_loss[epoch].mean())
                postfix = _common.epoch_postfix(float(train_loss[epoch].mean()), float(epoch_correct.mean()), mu, val_mean)
                bar.set_postfix(postfix, refresh=False)
            if self.verbose >= 2 and (epoch % 10 == 0 or epoch == n_epochs - 1):
                msg = f"epoch {epoch}: train loss {train_loss[epoch].mean():.4f}"
                if val_loss is not None:
                    msg += f", val loss {val_loss[epoch].mean():.4f}"
                bar.write(msg)
        bar.close()

        net.load_state_dict(best_state)
        net.eval()
        self.net_ = net
        self.device_ = device
        self.precision_ = precision
        self.update_ = "fused" if fused_step is not None else "autograd"
        self.gemm_ = fused_step.gemm if fused_step is not None else "mkl"
        self.n_members_ = n_members
        self.n_epochs_ = n_epochs
        self.obs_dim_, self.act_dim_ = dataset.obs_dim, dataset.act_dim
        self.n_features_in_ = dataset.obs_dim + dataset.act_dim
        self.segment_length_ = length
        self.best_epoch_ = best_epoch
        self.best_loss_ = best_loss.cpu().numpy()
        self.history_ = {"train_loss": train_loss}
        if val_loss is not None:
            self.history_["val_loss"] = val_loss
        self.train_accuracy_ = self.member_accuracy(preferences)
        self.train_accuracy_mean_ = float(np.mean(self.train_accuracy_))
        self.val_accuracy_ = self.member_accuracy(val_preferences) if val_preferences is not None else None
        self.val_accuracy_mean_ = float(np.mean(self.val_accuracy_)) if self.val_accuracy_ is not None else None
        return self

    @torch.no_grad()
    def _pair_returns(self, net: EnsembleMLP, feats: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Per-member segment returns (E, M, 2) of every pair, all members on the same pairs."""
        rewards = torch.cat([net(feats[c]) for c in torch.split(torch.arange(len(feats), device=feats.device), 65536)], 1)
        return rewards[:, rows].sum(-1)

    def _pair_losses(self, net: EnsembleMLP, feats: torch.Tensor, rows: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        ret = self._pair_returns(net, feats, rows)
        return preference_loss(ret[..., 0], ret[..., 1], mu.expand(ret.shape[0], -1), self.kind)

    # ------------------------------------------------------------------ prediction
    def _check_fitted(self) -> None:
        if not hasattr(self, "net_"):
            raise RuntimeError("this RewardEnsemble is not fitted yet; call fit(preferences) or RewardEnsemble.load(path)")

    @torch.no_grad()
    def predict_members(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Per-member per-step rewards, shape (n_members, N), float32."""
        self._check_fitted()
        obs, act = _common.check_inputs(observations, actions, self.obs_dim_, self.act_dim_, "RewardEnsemble.predict")
        out = np.empty((self.n_members_, obs.shape[0]), dtype=np.float32)
        for lo in range(0, obs.shape[0], self.predict_batch_size):
            hi = lo + self.predict_batch_size
            x = torch.as_tensor(self._features(obs[lo:hi], act[lo:hi]), device=self.device_)
            out[:, lo:hi] = self.net_(x).cpu().numpy()
        return out

    def predict(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Ensemble-mean per-step reward (paper Eq. 3), shape (N,), float32."""
        return self.predict_members(observations, actions).mean(axis=0)

    def segment_stats(
        self, dataset: OfflineDataset, episodes: np.ndarray, starts: np.ndarray, length: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicted return R = sum_t mean_n r_n (Eq. 4) and uncertainty u = sqrt(sum_t var_n r_n) (Eq. 5, population
        variance across members) of each segment; two float64 arrays of shape (M,)."""
        self._check_fitted()
        _common.check_dataset_dims(dataset, self.obs_dim_, self.act_dim_, "RewardEnsemble.segment_stats")
        idx = dataset.segment_indices(episodes, starts, length)  # (M, L)
        flat = idx.reshape(-1)
        r = self.predict_members(dataset.observations[flat], dataset.actions[flat]).astype(np.float64)
        r = r.reshape(self.n_members_, *idx.shape)  # (E, M, L)
        r_bar = r.mean(axis=0)
        var = ((r - r_bar) ** 2).mean(axis=0)
        return r_bar.sum(axis=1), np.sqrt(var.sum(axis=1))

    def prob_second(self, preferences: PreferenceDataset) -> np.ndarray:
        """Each member's P(second preferred) for every pair, shape (n_members, M)."""
        self._check_fitted()
        ds = _common.bound_dataset(preferences, "RewardEnsemble.prob_second")
        _common.check_dataset_dims(ds, self.obs_dim_, self.act_dim_, "RewardEnsemble.prob_second")
        feats, rows = self._pair_table(preferences, self.device_)
        ret = self._pair_returns(self.net_, feats, rows)
        return preference_prob(ret[..., 0], ret[..., 1], self.kind).cpu().numpy()

    def member_accuracy(self, preferences: PreferenceDataset) -> np.ndarray:
        """Each member's accuracy over the non-tie pairs (NaN if all pairs are ties), shape (n_members,)."""
        return _common.accuracy(preferences.mu, self.prob_second(preferences))

    def score(self, preferences: PreferenceDataset) -> float:
        """Accuracy over the non-tie pairs of the ensemble-mean reward model (the relabeling reward)."""
        self._check_fitted()
        ds = _common.bound_dataset(preferences, "RewardEnsemble.score")
        _common.check_dataset_dims(ds, self.obs_dim_, self.act_dim_, "RewardEnsemble.score")
        feats, rows = self._pair_table(preferences, self.device_)
        ret = self._pair_returns(self.net_, feats, rows).mean(0)
        return float(_common.accuracy(preferences.mu, preference_prob(ret[:, 0], ret[:, 1], self.kind).cpu().numpy()))

    def _features(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The models' input rows ``[obs | act]``, float32, observations standardised if ``normalize_obs``."""
        obs = observations if self.obs_mean_ is None else (observations - self.obs_mean_) / self.obs_std_
        return np.concatenate([obs, actions], axis=1).astype(np.float32, copy=False)

    def _pair_table(self, preferences: PreferenceDataset, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (U, obs + act) of the U distinct rows the pairs use, and each pair's rows into them (M, 2, L)."""
        dataset = preferences.dataset
        rows = _common.pair_rows(preferences)
        unique, inverse = np.unique(rows, return_inverse=True)
        obs = check_array(dataset.observations[unique], "observations")
        act = check_array(dataset.actions[unique], "actions")
        feats = torch.as_tensor(self._features(obs, act), dtype=torch.float32, device=device)
        return feats, torch.as_tensor(inverse.reshape(rows.shape), dtype=torch.long, device=device)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, force: bool = True) -> Path:
        """Write hyper-parameters, weights, dims and fit results to a torch file (atomic)."""
        self._check_fitted()
        obj = {
            "format": "RewardEnsemble",
            "version": _common.FILE_FORMAT_VERSION,
            "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.get_params().items()},
            "obs_dim": self.obs_dim_,
            "act_dim": self.act_dim_,
            "n_members": self.n_members_,
            "segment_length": self.segment_length_,
            "precision_": self.precision_,
            "update_": self.update_,
            "gemm_": self.gemm_,
            "obs_mean": None if self.obs_mean_ is None else torch.as_tensor(self.obs_mean_),
            "obs_std": None if self.obs_std_ is None else torch.as_tensor(self.obs_std_),
            "state_dict": {k: v.detach().cpu() for k, v in self.net_.state_dict().items()},
            "fit": {
                "best_epoch": torch.as_tensor(self.best_epoch_),
                "best_loss": torch.as_tensor(self.best_loss_),
                "train_accuracy": torch.as_tensor(self.train_accuracy_),
                "val_accuracy": None if self.val_accuracy_ is None else torch.as_tensor(self.val_accuracy_),
                **{f"history_{k}": torch.as_tensor(v) for k, v in self.history_.items()},
            },
        }
        return _common.save_checkpoint(obj, path, force)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | None = None) -> RewardEnsemble:
        """Load a file written by ``save``; ``device`` overrides the saved device setting."""
        obj = _common.load_checkpoint(path, "RewardEnsemble")
        params = dict(obj["params"])
        params["hidden_sizes"] = tuple(params["hidden_sizes"])
        params["device"] = _common.loaded_device(params["device"], device)
        model = cls(**params)
        model.device_ = _common.resolve_device(model.device)
        model.precision_ = obj.get("precision_", "fp32")
        model.update_, model.gemm_ = obj.get("update_", "autograd"), obj.get("gemm_", "mkl")
        stats = obj.get("obs_mean"), obj.get("obs_std")
        model.obs_mean_, model.obs_std_ = (None, None) if stats[0] is None else (stats[0].numpy(), stats[1].numpy())
        model.net_ = model._build(obj["obs_dim"] + obj["act_dim"], None)
        model.net_.load_state_dict(obj["state_dict"])
        model.net_.to(model.device_).eval()
        model.n_members_ = obj["n_members"]
        model.obs_dim_, model.act_dim_ = obj["obs_dim"], obj["act_dim"]
        model.n_features_in_ = model.obs_dim_ + model.act_dim_
        model.segment_length_ = obj["segment_length"]
        fit = obj["fit"]
        model.best_epoch_ = fit["best_epoch"].numpy()
        model.best_loss_ = fit["best_loss"].numpy()
        model.train_accuracy_ = fit["train_accuracy"].numpy()
        model.train_accuracy_mean_ = float(np.mean(model.train_accuracy_))
        model.val_accuracy_ = None if fit["val_accuracy"] is None else fit["val_accuracy"].numpy()
        model.val_accuracy_mean_ = None if model.val_accuracy_ is None else float(np.mean(model.val_accuracy_))
        model.history_ = {k[len("history_") :]: v.numpy() for k, v in fit.items() if k.startswith("history_")}
        model.n_epochs_ = len(model.history_["train_loss"])
        return model


