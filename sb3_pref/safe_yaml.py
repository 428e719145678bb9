"""YAML that a person did not write by hand is read through here: plain data only, bounded in size and depth.

``yaml.safe_load`` builds no objects, but it still expands anchors and aliases (a few hundred bytes can make a
value of billions of elements: the "billion laughs"), recurses once per nesting level (a deep file ends in a
``RecursionError``), and reads whatever bytes it is given. These readers refuse, each with one ``DataError`` line:

- a document that holds more than ``MAX_EXPANDED_NODES`` values once its aliases (``*a``) are written out (anchors
  and aliases are fine, as in the packaged hyperparameter files; a bomb is not), or an alias inside its own anchor;
- nesting deeper than ``MAX_DEPTH`` levels;
- a file over ``MAX_YAML_BYTES``, a folder, or bytes that are not UTF-8 text.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from sb3_pref.utils import DataError, shorten

MAX_DEPTH = 64
MAX_YAML_BYTES = 4 << 20
MAX_EXPANDED_NODES = 200_000


class YAMLRefused(DataError):
    """Valid YAML that these readers do not build (an alias, too deep)."""


class _Loader(yaml.SafeLoader):
    """``SafeLoader`` with a nesting limit and a cap on the size of the value once its aliases are expanded, both
    checked on the composed node graph, before any value is built."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise YAMLRefused(f"line {mark.line + 1}, column {mark.column + 1}: nested deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def compose_document(self) -> Any:
        node = super().compose_document()
        sizes: dict[int, int] = {}
        _expanded_size(node, sizes, set())
        return node


def _expanded_size(node: yaml.Node, sizes: dict[int, int], open_nodes: set[int]) -> int:
    """Nodes in ``node`` with every alias written out (each shared node counted once per use, computed once)."""
    key = id(node)
    if key in sizes:
        return sizes[key]
    if key in open_nodes:
        mark = node.start_mark
        raise YAMLRefused(f"line {mark.line + 1}, column {mark.column + 1}: an alias refers to the value that holds it")
    open_nodes.add(key)
    total = 1
    if isinstance(node, yaml.SequenceNode):
        total += sum(_expanded_size(child, sizes, open_nodes) for child in node.value)
    elif isinstance(node, yaml.MappingNode):
        total += sum(_expanded_size(k, sizes, open_nodes) + _expanded_size(v, sizes, open_nodes) for k, v in node.value)
    else:
        total += len(node.value) // 64  # long strings weigh by their length
    open_nodes.discard(key)
    if total > MAX_EXPANDED_NODES:
        mark = node.start_mark
        raise YAMLRefused(f"line {mark.line + 1}, column {mark.column + 1}: expands to over {MAX_EXPANDED_NODES} values once "
                          "its aliases are written out")
    sizes[key] = total
    return total


def _yaml_error(exc: yaml.YAMLError) -> str:
    """A PyYAML error as one line: what went wrong and where."""
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem:
        mark = exc.problem_mark
        # a tag is named in full and needs no place; a syntax error does
        constructor = isinstance(exc, yaml.constructor.ConstructorError)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None and not constructor else ""
        context = f"{exc.context}: " if exc.context else ""
        return " ".join(f"{context}{exc.problem}".split()) + where
    return " ".join(str(exc).split())


def loads(text: str) -> Any:
    """Parse ``text`` as plain YAML. A refused construct raises ``YAMLRefused`` (a ``DataError``) naming the text;
    a syntax error raises ``yaml.YAMLError`` as ``yaml.safe_load`` does."""
    try:
        return yaml.load(text, Loader=_Loader)
    except YAMLRefused as exc:
        raise YAMLRefused(f"{shorten(text, 60)!r}: {exc}") from None


def load_file(path: str | os.PathLike) -> Any:
    """The plain data in the YAML file ``path``; any problem (missing, a folder, too large, not UTF-8, not YAML, an
    alias, too deep) is one ``DataError`` line naming the file."""
    path = Path(path)
    if path.is_dir():
        raise DataError("is a folder, not a YAML file", path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_YAML_BYTES + 1)
    except OSError as exc:
        raise DataError(f"cannot read this file ({exc.strerror or exc})", path) from None
    if len(raw) > MAX_YAML_BYTES:
        raise DataError(f"is over {MAX_YAML_BYTES >> 20} MiB, too large for a YAML config", path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise DataError(f"is not UTF-8 text (byte 0x{raw[exc.start]:02x} on line {line}); save it as UTF-8", path) from None
    try:
        return yaml.load(text, Loader=_Loader)
    except YAMLRefused as exc:
        raise DataError(str(exc), path) from None
    except yaml.YAMLError as exc:
        raise DataError(f"not plain YAML ({_yaml_error(exc)})", path) from None
