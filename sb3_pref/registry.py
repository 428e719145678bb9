"""One registry per kind of part (augmenters, reward models, algorithms), and the plugin loader.

A registry maps a name to a class. Built-in entries may be given as ``"module:attr"`` strings, imported on first
use, so listing the names stays cheap. A user's own part is registered from the user's module::

    from sb3_pref.augment import BaseAugmenter, register_augmenter

    @register_augmenter("mine")
    class MyAugmenter(BaseAugmenter): ...

and the module is loaded with ``--import mymodule`` on the command line (``load_plugins``) or by an entry point in
the ``sb3_pref.plugins`` group of an installed package (``load_entry_points``). Configuration files never import
anything.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Generic, TypeVar

from sb3_pref.utils import DataError

T = TypeVar("T")
ENTRY_POINT_GROUP = "sb3_pref.plugins"


class UnknownNameError(DataError, KeyError):
    """A name that is not in a registry (a ``DataError`` for the CLIs, a ``KeyError`` for mapping code)."""

    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0])


class Registry(Mapping[str, T], Generic[T]):
    """Name -> class, in registration order. ``registry["name"]`` fails with the closest names suggested."""

    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, T | str] = {}
        self._info: dict[str, dict[str, Any]] = {}

    def register(self, name: str, obj: T | str | None = None, *, replace: bool = False, **info: Any) -> Any:
        """Add ``obj`` under ``name``; without ``obj``, a class decorator. ``info`` is kept for the kind's own use
        (e.g. a reward model's default arguments)."""
        if not isinstance(name, str) or not name or "+" in name or name != name.strip():
            raise ValueError(f"{self.kind} name must be a non-empty string without '+' or spaces, got {name!r}")

        def add(value: T | str) -> T | str:
            if name in self._entries and not replace and self._entries[name] is not value:
                raise ValueError(f"{self.kind} {name!r} is already registered; pass replace=True to replace it")
            self._entries[name] = value
            self._info[name] = dict(info)
            return value

        if obj is None:
            return add
        add(obj)
        return obj

    def unregister(self, name: str) -> None:
        self._entries.pop(name, None)
        self._info.pop(name, None)

    def info(self, name: str) -> dict[str, Any]:
        self[name]  # the error for an unknown name
        return dict(self._info[name])

    def __getitem__(self, name: str) -> T:
        if name not in self._entries:
            raise UnknownNameError(self.unknown_message(name))
        value = self._entries[name]
        if isinstance(value, str):
            module, _, attr = value.partition(":")
            value = getattr(importlib.import_module(module), attr)
            self._entries[name] = value
        return value  # type: ignore[return-value]

    def unknown_message(self, name: Any, choices: list[str] | None = None) -> str:
        choices = list(self._entries) if choices is None else choices
        return unknown_message(self.kind, name, choices)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._entries)})"


def unknown_message(kind: str, name: Any, choices: list[str]) -> str:
    """``unknown <kind> 'x' (did you mean 'y'?); choose one of a, b, c``."""
    close = difflib.get_close_matches(str(name), choices, n=1, cutoff=0.5)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown {kind} {name!r}{hint}; choose one of {', '.join(choices)}"


def load_plugins(modules: list[str] | tuple[str, ...] | None) -> list[str]:
    """Import the user's modules (``--import mymodule``), which register their parts; returns their names."""
    loaded = []
    for name in modules or ():
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise DataError(f"cannot import plugin module {name!r} ({exc})", field="--import") from exc
        loaded.append(name)
    return loaded


_ENTRY_POINTS_LOADED = False


def load_entry_points(loader: Callable[[Any], Any] | None = None) -> list[str]:
    """Load every entry point of the ``sb3_pref.plugins`` group once (installed packages that add parts)."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return []
    _ENTRY_POINTS_LOADED = True
    from importlib.metadata import entry_points

    names = []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            (loader or (lambda e: e.load()))(ep)
        except ImportError as exc:  # a broken or half-installed plugin package: name it, no traceback
            package = f" of package {ep.dist.name!r}" if getattr(ep, "dist", None) is not None else ""
            raise DataError(
                f"cannot load the {ENTRY_POINT_GROUP} entry point {ep.name!r} = {ep.value!r}{package} ({exc}); "
                "reinstall or uninstall that package"
            ) from exc
        names.append(ep.name)
    return names
