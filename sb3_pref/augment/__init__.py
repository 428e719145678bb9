"""Augment stage: CUDA and the baseline feedback augmenters, plus their diagnostics."""

from __future__ import annotations

from typing import Any

from sb3_pref.augment.base import BaseAugmenter
from sb3_pref.augment.baselines import (
    BucketConfidenceAugmenter,
    ConfidenceAugmenter,
    NoAugmenter,
    RandomAugmenter,
    UncertaintyAugmenter,
)
from sb3_pref.augment.cuda import CUDAAugmenter
from sb3_pref.augment.ranking import LiREAugmenter, SeqRankAugmenter
from sb3_pref.registry import Registry, UnknownNameError, unknown_message

# Every augmenter by name. What a method needs follows from its class: ``uses_score_model`` (a score ensemble
# fitted on the labeled pairs) and ``uses_teacher`` (it spends the label budget on scripted-teacher queries).
AUGMENTERS: Registry[type[BaseAugmenter]] = Registry("augmenter")
for _cls in (
    NoAugmenter,
    CUDAAugmenter,
    RandomAugmenter,
    ConfidenceAugmenter,
    UncertaintyAugmenter,
    BucketConfidenceAugmenter,
    LiREAugmenter,
    SeqRankAugmenter,
):
    AUGMENTERS.register(_cls.name, _cls)


def register_augmenter(name: str, cls: type | None = None, *, replace: bool = False) -> Any:
    """Register an augmenter class under ``name`` (also a class decorator). The class follows ``BaseAugmenter``:
    hyper-parameters in ``__init__``, ``fit(preferences, score_model, dataset=)`` filling ``pairs_`` and
    ``refined_``. See docs/adding-an-augmenter.md."""
    if cls is None:
        return lambda c: register_augmenter(name, c, replace=replace)
    if not isinstance(cls, type) or not hasattr(cls, "fit"):
        raise TypeError(f"register_augmenter({name!r}): expected a class with a fit method, got {cls!r}")
    AUGMENTERS.register(name, cls, replace=replace)
    return cls


def augment_methods() -> list[str]:
    """Every augmentation method: each registered augmenter, and ``X+Y`` for an X that makes its own labels (LiRE,
    SeqRank) followed by a Y that uses a score ensemble (e.g. ``lire+cuda``: CUDA on LiRE's feedback)."""
    names = list(AUGMENTERS)
    teacher = [n for n in names if AUGMENTERS[n].uses_teacher]
    scored = [n for n in names if AUGMENTERS[n].uses_score_model]
    return names + [f"{t}+{s}" for t in teacher for s in scored]


def split_method(method: str) -> tuple[str | None, str]:
    """``"lire+cuda"`` -> ``("lire", "cuda")``; ``"cuda"`` -> ``(None, "cuda")``. Checks the names."""
    if method not in augment_methods():
        raise UnknownNameError(unknown_message("augmentation method", method, augment_methods()))
    first, _, second = method.partition("+")
    return (first, second) if second else (None, first)


def make_augmenter(name: str, **kwargs: Any) -> BaseAugmenter:
    """Build an augmenter by name (one of ``AUGMENTERS``); ``kwargs`` go to its constructor."""
    key = name if name in AUGMENTERS else name.lower().replace("-", "_")
    cls = AUGMENTERS[key]
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise TypeError(f"{cls.__name__}: {exc}") from exc


__all__ = [
    "AUGMENTERS",
    "BaseAugmenter",
    "BucketConfidenceAugmenter",
    "CUDAAugmenter",
    "ConfidenceAugmenter",
    "LiREAugmenter",
    "NoAugmenter",
    "RandomAugmenter",
    "SeqRankAugmenter",
    "UncertaintyAugmenter",
    "augment_methods",
    "make_augmenter",
    "register_augmenter",
    "split_method",
]
