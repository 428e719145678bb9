"""Time to train a reward ensemble: the vectorized ``RewardEnsemble.fit`` vs a Python loop over members.

The loop trains each member as a plain ``nn.Sequential`` with its own Adam, on the same initial weights and the
same per-member shuffles, with the same loss and the same best-training-loss checkpointing: identical math, so
the final weights agree (up to float rounding, printed). Run:

    python benchmarks/speed/ensemble_speed.py            # 7 exp members, 500 pairs x 25 steps, obs 39, act 4, 3 epochs
    python benchmarks/speed/ensemble_speed.py --threads 1    # one torch thread (less contention on a shared machine)

The two are timed in interleaved blocks (``harness.run_blocks``); the rows go to
``benchmarks/results/speed/ensemble_speed.csv``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Recorder, add_arguments, run_blocks

from sb3_pref.data import OfflineDataset, PreferenceDataset
from sb3_pref.reward import RewardEnsemble
from sb3_pref.reward import _common
from sb3_pref.reward.networks import output_activation, preference_loss
from sb3_pref.utils import obs_stats


def make_data(n_pairs: int, length: int, obs_dim: int, act_dim: int, seed: int = 0) -> PreferenceDataset:
    rng = np.random.default_rng(seed)
    n_eps, ep_len = 40, 100
    obs = rng.normal(size=(n_eps * ep_len, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n_eps * ep_len, act_dim)).astype(np.float32)
    rew = obs @ rng.normal(size=obs_dim)
    ds = OfflineDataset(
        obs, act, rew, obs, np.zeros(len(obs), bool), np.zeros(len(obs), bool), np.zeros(len(obs), bool),
        np.arange(0, n_eps * ep_len + 1, ep_len),
    )
    e1, s1 = ds.sample_segments(n_pairs, length, "train", rng)
    e2, s2 = ds.sample_segments(n_pairs, length, "train", rng)
    mu = (ds.segment_returns(e2, s2, length) > ds.segment_returns(e1, s1, length)).astype(np.float32)
    return PreferenceDataset(e1, s1, e2, s2, mu, length_1=length, dataset=ds)


def fit_looped(model: RewardEnsemble, prefs: PreferenceDataset) -> list[torch.nn.Sequential]:
    """The same training as ``model.fit(prefs)``, one member at a time with plain ``nn.Sequential`` models."""
    generator = torch.Generator().manual_seed(_common.torch_seed(model.random_state))
    if model.normalize_obs:  # the features fit() trains on: observations standardised by the dataset's statistics
        model.obs_mean_, model.obs_std_ = obs_stats(prefs.dataset.observations)
    else:
        model.obs_mean_ = model.obs_std_ = None
    feats, rows = model._pair_table(prefs, torch.device("cpu"))
    mu = torch.as_tensor(prefs.mu)
    init = model._build(feats.shape[1], generator)
    n_members, n_pairs, length = init.n_members, rows.shape[0], rows.shape[2]
    n_epochs = _common.capped_epochs(model.n_epochs, model.max_steps, n_pairs, model.batch_size)
    perms = [torch.argsort(torch.rand(n_members, n_pairs, generator=generator), dim=1) for _ in range(n_epochs)]
    members = []
    for i in range(n_members):
        net = init.member(i)
        optimizer = torch.optim.Adam(net.parameters(), lr=model.learning_rate)
        best_loss, best_state = float("inf"), None
        for epoch in range(n_epochs):
            total = torch.zeros(())
            for lo in range(0, n_pairs, model.batch_size):
                batch = perms[epoch][i, lo : lo + model.batch_size]
                r = output_activation(net(feats[rows[batch].reshape(-1)]).squeeze(-1), model.kind)
                ret = r.reshape(len(batch), 2, length).sum(-1)
                losses = preference_loss(ret[:, 0], ret[:, 1], mu[batch], model.kind)
                optimizer.zero_grad(set_to_none=True)
                losses.mean().backward()
                optimizer.step()
                total += losses.detach().sum()
            if float(total / n_pairs) < best_loss:
                best_loss = float(total / n_pairs)
                best_state = {k: v.clone() for k, v in net.state_dict().items()}
        net.load_state_dict(best_state)
        members.append(net)
    return members


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", default="exp", choices=["exp", "linear"])
    parser.add_argument("--members", type=int, default=7)
    parser.add_argument("--pairs", type=int, default=500)
    parser.add_argument("--length", type=int, default=25)
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--hidden", type=int, default=256, help="width of the two hidden layers")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2, help="interleaved timed blocks of each (best is kept)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own setting)")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "auto", "bf16"],
                        help="the vectorized ensemble's (the looped baseline is fp32; bf16 speed: precision_speed.py)")
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    prefs = make_data(args.pairs, args.length, args.obs_dim, args.act_dim)
    model = RewardEnsemble(
        kind=args.kind, n_members=args.members, hidden_sizes=(args.hidden, args.hidden), n_epochs=args.epochs, random_state=0,
        precision=args.precision,
    )
    params = {k: getattr(args, k) for k in ("kind", "members", "pairs", "length", "obs_dim", "act_dim", "hidden",
                                            "epochs", "repeats", "precision")}
    rec = Recorder.from_args("ensemble_speed", args, params)
    looped: list[torch.nn.Sequential] = []

    def loop() -> None:
        looped[:] = fit_looped(model, prefs)

    def vectorized() -> None:
        model.fit(prefs)

    # warm-up: the first fit of each pays one-off allocations and lazy imports that are not what is timed
    rec.extend(run_blocks({"looped": loop, "vectorized": vectorized}, blocks=args.repeats, warmup=True))

    x = torch.as_tensor(np.concatenate([prefs.dataset.observations[:2000], prefs.dataset.actions[:2000]], 1))
    with torch.no_grad():
        ref = torch.stack([output_activation(m(x).squeeze(-1), args.kind) for m in looped]).numpy()
    diff = float(np.abs(model.predict_members(x[:, : args.obs_dim].numpy(), x[:, args.obs_dim :].numpy()) - ref).max())
    print(rec.header())
    print(
        f"{args.members} {args.kind} members, {args.pairs} pairs x {args.length} steps, "
        f"obs {args.obs_dim}, act {args.act_dim}, hidden {args.hidden}x{args.hidden}, "
        f"{args.epochs} epochs, batch 32, torch threads {torch.get_num_threads()}"
    )
    print(rec.table(baseline="looped"))
    print(f"max |prediction difference| after training: {diff:.2e}")
    rec.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
