"""LiRE's dataset protocol (Choi et al. 2024, the paper's datasets): SAC trained online on the ground-truth
reward, and per task the first ``q`` x 100k transitions of each SAC run, ``q`` chosen per task so that the buffer
holds a medium share of successful episodes (LiRE's Table 1 / appendix; /work/shared/notes/reference-facts.md).

LiRE concatenates 3 SAC runs per task; ``lire_buffer(runs=1)`` is the allowed cut (one run), stated in every card.
The collection is resumable (checkpoint.py): a killed one continues bit for bit from its last checkpoint.

q is where PEBBLE's online policy neared 50 % success. Where our SAC learns faster or slower, the protocol's other
cut is our own run's 50 % point (``cut="success50"``): the run up to the first episode at which its last 50
episodes succeed at 50 %. It is a prefix of the same seed's q x 100k run when our SAC is faster, and runs on past
q x 100k when it is slower; either way the card reports both cuts. The whole run stays beside the cut
(``<name>.run.npz``), so that the cut can be moved without running SAC again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pref.data.collect import collect_dataset
from sb3_pref.data.collect.cache import card_path, dataset_card, format_card, load_existing, write_card
from sb3_pref.data.collect.sources import first_success_window, sac_card_params
from sb3_pref.data.dataset import OfflineDataset
from sb3_pref.envs.make import canonical_name
from sb3_pref.utils import DataError, data_root

# q per task, in units of LIRE_UNIT transitions (LiRE's released buffers)
LIRE_Q = {
    "box-close": 8, "button-press-topdown": 1, "button-press-topdown-wall": 1.5, "dial-turn": 3,
    "drawer-open": 1, "lever-pull": 3, "sweep-into": 1, "sweep": 7,
}  # fmt: skip
LIRE_UNIT = 100_000
LIRE_RUNS = 3  # LiRE's SAC runs per task
DEFAULT_CHECKPOINT_EVERY = 10_000  # a multiple of MetaWorld's 500-step episodes
RETURN_BINS = 10
CUTS = ("q", "success50")
# LiRE's "about 50 % success", over the last 50 training episodes: over 10 (binomial error 0.16 at 50 %) a policy
# that succeeds a quarter of the time shows 5 in 10 by chance (button-press-topdown: at episode 24, 21 % successful)
SUCCESS_TARGET, SUCCESS_WINDOW = 0.5, 50
SUCCESS50_MAX_STEPS = 1_000_000  # the cap of a run that has to go on past q x 100k to reach its 50 % point
# SAC's settings in the protocol's runs, over SB3's defaults (sac_kwargs= adds to and overrides them): PEBBLE's
# initial entropy coefficient ("init_temperature" 0.1; SB3 starts it at 1.0). docs/analysis/lire-sac.md: on
# dial-turn, success per 40 episodes reached 0.38 by 140k steps from 0.1, and at most 0.23 in 290k from 1.0.
LIRE_SAC: dict[str, Any] = {"ent_coef": "auto_0.1"}
# per task, over LIRE_SAC: box-close's critics diverge at SB3's learning rate of 3e-4 from either entropy start
# (min Q 142 against a return-to-go of 29 at 150k steps) and track the returns at 1e-4 (docs/analysis/lire-sac.md)
LIRE_SAC_TASK: dict[str, dict[str, Any]] = {"box-close": {"learning_rate": 1e-4}}


def lire_steps(task: str) -> int:
    """The transitions LiRE keeps of each SAC run on ``task``: q x 100k."""
    name = canonical_name(task)
    if name not in LIRE_Q:
        raise DataError(f"LiRE's protocol has no q for {task!r}; its tasks: {', '.join(LIRE_Q)}", field="env")
    return round(LIRE_Q[name] * LIRE_UNIT)


def lire_card(dataset: OfflineDataset, task: str, runs: int, cut: str = "q") -> dict[str, Any]:
    """The protocol's figures of a buffer: steps, success fraction, a return histogram and the fingerprint."""
    return {
        "protocol": "lire", "q": LIRE_Q[canonical_name(task)], "steps_per_run": lire_steps(task), "runs": runs,
        "runs_lire": LIRE_RUNS, "cut": None if runs >= LIRE_RUNS else f"{runs} SAC run(s) instead of LiRE's {LIRE_RUNS}",
        "cut_at": cut, **_figures(dataset),
        # where this buffer's SAC reaches LiRE's "about 50 % success" (SUCCESS_WINDOW episodes): the other cut the
        # protocol allows when our SAC learns faster or slower than PEBBLE's (one run only)
        "success_50_step": success_step(dataset) if runs == 1 else None, "success_window": SUCCESS_WINDOW,
    }  # fmt: skip


def _figures(dataset: OfflineDataset) -> dict[str, Any]:
    counts, edges = np.histogram(dataset.episode_returns, bins=RETURN_BINS)
    return {
        "transitions": len(dataset), "episodes": dataset.n_episodes,
        "success_fraction": float(dataset.episode_successes.mean()),
        "return_histogram": {"counts": counts.tolist(), "edges": [float(e) for e in edges]},
        "fingerprint": dataset.fingerprint(),
    }  # fmt: skip


def success_step(dataset: OfflineDataset, target: float | None = None, window: int | None = None) -> int | None:
    """The transitions up to the end of the first episode at which the last ``window`` episodes (default
    ``SUCCESS_WINDOW``) succeed at ``target`` (default ``SUCCESS_TARGET``) or more (None: never within the buffer)."""
    target = SUCCESS_TARGET if target is None else target
    window = SUCCESS_WINDOW if window is None else window
    last = first_success_window(dataset.episode_successes, target, window)  # the test SAC's stop applies
    return None if last is None else int(np.cumsum(dataset.episode_lengths)[last])


def prefix(dataset: OfflineDataset, steps: int) -> OfflineDataset:
    """The whole episodes of ``dataset`` that end within its first ``steps`` transitions."""
    n = int(np.searchsorted(np.cumsum(dataset.episode_lengths), steps, side="right"))
    return dataset.subset(np.arange(n))


def lire_buffer(
    task: str,
    seed: int = 0,
    runs: int = 1,
    out: str | os.PathLike | None = None,
    cut: str = "q",
    q_buffer: str | os.PathLike | None = None,
    max_steps: int = SUCCESS50_MAX_STEPS,
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY,
    checkpoint_dir: str | os.PathLike | None = None,
    force: bool = False,
    progress: bool = True,
    verbose: bool = True,
    **kw: Any,
) -> OfflineDataset:
    """The LiRE-style buffer of ``task``, resumable; its card gets the ``lire`` block of ``lire_card``. ``kw`` goes
    to ``collect_dataset`` (e.g. ``sac_kwargs``).

    :param cut: ``"q"``: ``runs`` SAC runs (seeds ``seed``, ``seed + 1``, ...) of q x 100k transitions each.
        ``"success50"``: one SAC run up to its own 50 % point. Without ``q_buffer`` SAC runs until both q x 100k
        steps and its 50 % point are behind it (at most ``max_steps``); the buffer is the run up to its 50 % point,
        and the card's ``q_cut`` holds the figures of its first q x 100k transitions (the q cut of the same seed,
        bit for bit). A run that never reaches 50 % keeps all ``max_steps`` and says so (``success50_reached``).
    :param q_buffer: for ``"success50"``: the same seed's q-cut buffer, when its SAC reached 50 % within it; the
        buffer is then its prefix, and no SAC runs.
    SAC runs with ``LIRE_SAC`` (and the task's ``LIRE_SAC_TASK``) over SB3's defaults; ``sac_kwargs`` in ``kw`` adds
    to and overrides them.
    """
    if cut not in CUTS:
        raise DataError(f"unknown cut {cut!r}; expected one of {CUTS}", field="cut")
    steps = lire_steps(task)
    if cut == "success50" and runs != 1:
        raise DataError(f"the success50 cut is one SAC run's own 50 % point; got runs={runs}", field="runs")
    if cut == "q" and q_buffer is not None:
        raise DataError("q_buffer only goes with cut='success50'", field="q_buffer")
    if cut == "success50" and (isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < steps):
        raise DataError(f"must be an integer of at least q x 100k = {steps} for {task}, got {max_steps!r}",
                        field="max_steps")  # fmt: skip
    target = lire_path(task, seed, runs, cut) if out is None else Path(out)
    if target.suffix != ".npz":
        target = target.with_name(target.name + ".npz")
    if target.exists() and not force:
        return load_existing(target, "LiRE-style buffer", verbose)
    kw["sac_kwargs"] = {**LIRE_SAC, **LIRE_SAC_TASK.get(canonical_name(task), {}), **dict(kw.get("sac_kwargs") or {})}
    extra: dict[str, Any] = {}
    card_from = target  # the card whose extra fields (collect_seconds, ...) the new one keeps
    if cut == "q":
        dataset = collect_dataset(task, "sac", n_steps=steps, seed=seed, out=target, force=force, progress=progress,
                                  verbose=verbose, runs=runs, checkpoint_every=checkpoint_every,
                                  checkpoint_dir=checkpoint_dir, **kw)  # fmt: skip
    elif q_buffer is not None:
        run, at = _q_buffer(Path(q_buffer), task, seed, kw["sac_kwargs"])
        dataset = _save(prefix(run, at), target, force)
        extra.update(q_cut=_figures(run), derived_from=str(q_buffer), success50_reached=True)
        if verbose:
            print(f"Wrote {target}: the first {dataset.n_episodes} episodes of {q_buffer}, up to its 50 % point")
            print(format_card(dataset_card(dataset)))
    else:
        # the run goes to a file of its own, kept beside the cut (a kill in between leaves a run to cut)
        run_path = target.with_name(target.stem + ".run.npz")
        if run_path.is_file():
            run = OfflineDataset.load(run_path)
        else:
            run = collect_dataset(task, "sac", n_steps=max_steps, seed=seed, out=run_path, force=True,
                                  progress=progress, verbose=verbose, checkpoint_every=checkpoint_every,
                                  checkpoint_dir=checkpoint_dir, until_success=SUCCESS_TARGET,
                                  success_window=SUCCESS_WINDOW, success_min_steps=steps, **kw)  # fmt: skip
        at = success_step(run)
        dataset = _save(run if at is None else prefix(run, at), target, force)
        extra.update(q_cut=_figures(prefix(run, steps)), success50_reached=at is not None,
                     run={"steps": len(run), "episodes": run.n_episodes, "file": run_path.name})  # fmt: skip
        if at is None and verbose:
            print(f"[sb3-pref] {task}: SAC did not reach {SUCCESS_TARGET:.0%} success over {SUCCESS_WINDOW} episodes "
                  f"in {max_steps} steps; the buffer holds all of them")  # fmt: skip
        card_from = run_path
    old = json.loads(card_path(card_from).read_text()) if card_path(card_from).is_file() else {}
    keep = {k: v for k, v in old.items() if k not in dataset_card(dataset) and k != "lire"}
    write_card(dataset, target, **keep, lire={**lire_card(dataset, task, runs, cut), **extra})
    return dataset


def _save(dataset: OfflineDataset, target: Path, force: bool) -> OfflineDataset:
    """``dataset`` written to ``target`` under that file's name."""
    dataset.metadata["name"] = target.stem
    dataset.save(target, force=force)
    return dataset


def _q_buffer(path: Path, task: str, seed: int, sac: dict[str, Any]) -> tuple[OfflineDataset, int]:
    """The same seed's q-cut buffer at ``path``, checked to be one, made with the SAC settings ``sac``, and to reach
    50 % success within it, and the step of its 50 % point."""
    card_file = card_path(path)
    if not path.is_file():
        raise DataError("file not found", path, "q_buffer")
    if not card_file.is_file():
        raise DataError("no dataset card beside the buffer", card_file, "q_buffer")
    card = json.loads(card_file.read_text())
    lire = card.get("lire") or {}
    want = {"env": canonical_name(task), "seed": seed, "runs": 1, "cut_at": "q"}
    have = {"env": card.get("env"), "seed": card.get("seed"), "runs": lire.get("runs"), "cut_at": lire.get("cut_at", "q")}
    if not lire or have != want:
        raise DataError(f"not the q cut of one SAC run of {want['env']} with seed {seed} (its card: {have})", path,
                        "q_buffer")  # fmt: skip
    made, wanted = (card.get("params") or {}).get("sac") or {}, sac_card_params(sac)
    differ = [k for k, v in wanted.items() if made.get(k) != v]
    if differ:
        had = ", ".join(f"{k} {made[k]!r}" if k in made else f"{k} SB3's default" for k in differ)
        raise DataError(f"made with other SAC settings ({had}; these runs use {', '.join(f'{k} {sac[k]!r}' for k in differ)})",
                        path, "q_buffer")  # fmt: skip
    data = OfflineDataset.load(path)
    at = success_step(data)
    if at is None:
        raise DataError("its SAC never reaches 50 % success within q x 100k (slower than PEBBLE's); collect without "
                        "q_buffer to run SAC on past it", path, "q_buffer")  # fmt: skip
    return data, at


def lire_path(task: str, seed: int, runs: int, cut: str = "q") -> Path:
    """A LiRE-style buffer's place in the cache: ``<data_root>/datasets/<task>/lire-q<q>-r<runs>-s<seed>.npz``
    (``lire-s50-r1-s<seed>.npz`` for the success50 cut)."""
    name = canonical_name(task)
    stem = f"lire-q{LIRE_Q[name]:g}" if cut == "q" else "lire-s50"
    return data_root() / "datasets" / name / f"{stem}-r{runs}-s{seed}.npz"
