"""YAML for hand-edited files (config, calibration): safe, and a key given twice is an error.

PyYAML keeps the last of two equal keys without a word; in a config file that is a
setting silently ignored (``rate_hz: 60`` near the top, ``rate_hz: 90`` further down).

Aliases (``*name``) are capped: a document whose aliases would expand to more than
``MAX_EXPANDED_NODES`` nodes (an "alias bomb": a few kilobytes that expand to gigabytes)
is refused before anything is built, and files we write ourselves (calibration) refuse
aliases altogether (``allow_aliases=False``).
"""
from __future__ import annotations

import difflib
from typing import Any, Iterable

import yaml


class DuplicateKeyError(yaml.MarkedYAMLError):
    """``problem_mark`` is where the second occurrence starts."""


class AliasError(yaml.MarkedYAMLError):
    """Aliases where none are allowed, or more expansion than anyone writes by hand."""


MAX_EXPANDED_NODES = 100_000


class _StrictLoader(yaml.SafeLoader):
    pass


def _mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`: flattened by construct_mapping
            continue
        key = loader.construct_object(key_node, deep=deep)
        try:
            first = seen.get(key)
        except TypeError:  # an unhashable key: PyYAML reports it itself below
            continue
        if first is not None:
            raise DuplicateKeyError(
                None, None, f"{key!r} is given twice (first on line {first.start_mark.line + 1})",
                key_node.start_mark)
        seen[key] = key_node
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)


def error_line(e: yaml.YAMLError) -> str | None:
    """``"line N"`` (1-based) where a YAML error was found, if it says."""
    mark = getattr(e, "problem_mark", None)
    return f"line {mark.line + 1}" if mark is not None else None


def _check_aliases(root: yaml.Node, allow_aliases: bool) -> None:
    """Refuse aliases (``allow_aliases`` False) or an expansion beyond MAX_EXPANDED_NODES."""
    seen: dict[int, int] = {}  # node id -> its expanded size (a node seen again is an alias)

    def size(node: yaml.Node, depth: int) -> int:
        key = id(node)
        if key in seen:
            if not allow_aliases:
                raise AliasError(None, None, "aliases (*name) are not allowed in this file", node.start_mark)
            return seen[key]
        if depth > 200:
            raise AliasError(None, None, "nested more than 200 levels deep", node.start_mark)
        seen[key] = 1  # a recursive alias counts once
        n = 1
        if isinstance(node, yaml.SequenceNode):
            n += sum(size(c, depth + 1) for c in node.value)
        elif isinstance(node, yaml.MappingNode):
            n += sum(size(k, depth + 1) + size(v, depth + 1) for k, v in node.value)
        if n > MAX_EXPANDED_NODES:
            raise AliasError(None, None, f"its aliases expand to more than {MAX_EXPANDED_NODES:,} values "
                             "(an alias bomb?)", node.start_mark)
        seen[key] = n
        return n

    size(root, 0)


def load_yaml(text: str, allow_aliases: bool = True) -> Any:
    """Like ``yaml.safe_load``, but a duplicate key raises :class:`DuplicateKeyError` and a
    runaway alias expansion (or any alias, with ``allow_aliases=False``) :class:`AliasError`
    (both YAMLErrors, with the line)."""
    loader = _StrictLoader(text)  # a SafeLoader subclass
    try:
        try:
            root = loader.get_single_node()
        except RecursionError:
            raise AliasError(None, None, "nested too deeply to be a hand-written file", None) from None
        if root is None:
            return None
        _check_aliases(root, allow_aliases)
        try:
            return loader.construct_document(root)
        except (KeyError, AttributeError, ValueError, TypeError, OverflowError):
            # PyYAML's constructors fail with bare Python errors on an explicit tag whose value does not fit
            # it (``!!bool maybe``: KeyError, ``!!timestamp x``: AttributeError): the line and the value
            raise _bad_tagged_value(root) from None
    finally:
        loader.dispose()


class TagError(yaml.MarkedYAMLError):
    """A value that does not fit its explicit tag (``!!float abc``)."""


def _bad_tagged_value(root: yaml.Node) -> yaml.YAMLError:
    """The first scalar, in file order, that its own tag cannot build (each tried alone, by a fresh loader)."""
    stack, seen = [root], set()
    scalars = []
    while stack:
        node = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, yaml.ScalarNode):
            scalars.append(node)
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)
        elif isinstance(node, yaml.MappingNode):
            stack.extend(n for pair in node.value for n in pair)
    for node in sorted(scalars, key=lambda n: (n.start_mark.line, n.start_mark.column)):
        probe = _StrictLoader("")
        try:
            probe.construct_object(node)
        except (KeyError, AttributeError, ValueError, TypeError, OverflowError):
            tag = node.tag.rsplit(":", 1)[-1]
            return TagError(None, None, f"{node.value!r} is not a valid !!{tag}", node.start_mark)
        finally:
            probe.dispose()
    return TagError(None, None, "a value does not fit its tag", root.start_mark)


def unknown_key(keys: Iterable[Any], known: tuple[str, ...]) -> tuple[str, str] | None:
    """The first of ``keys`` not in ``known``, and a hint for the message: the nearest known key, else the
    known ones. (A misspelt optional key would otherwise read as its default, silently.)"""
    for k in keys:
        if k not in known:
            near = difflib.get_close_matches(str(k), known, n=1, cutoff=0.5)
            return str(k), (f"did you mean {near[0]!r}?" if near else "known: " + ", ".join(known))
    return None
