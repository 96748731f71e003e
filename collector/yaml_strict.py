"""YAML for input files that must not exhaust the machine: no anchors or aliases, bounded depth, no duplicate keys.

Used by the grid loader (`collector.grid_file`); errors carry the line number.
"""

from __future__ import annotations

from typing import Any

import yaml


def shorten(value: Any, limit: int = 120) -> str:
    """repr(value), cut to `limit` characters: an error line stays readable whatever the file held."""
    try:
        text = repr(value)
    except RecursionError:
        text = f"<deeply nested {type(value).__name__}>"
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class YamlRefused(yaml.YAMLError):
    def __init__(self, line: int, problem: str):
        super().__init__(problem)
        self.line, self.problem = line, problem


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader, refusing duplicate keys (it keeps the last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                dup = key in seen
            except TypeError:  # an unhashable key: PyYAML's own error follows
                continue
            if dup:
                raise YamlRefused(key_node.start_mark.line + 1, f"duplicate key {shorten(key, 60)}")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _prescan(text: str, max_depth: int) -> None:
    """Refuse anchors, aliases and deep nesting from the event stream, before any object is built: PyYAML's
    parser is iterative, its composer and constructor are recursive and expand every alias."""
    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        line = event.start_mark.line + 1
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise YamlRefused(line, "YAML anchors (&) and aliases (*) are not allowed in a grid file (yaml.dump writes "
                                  "them for objects used twice: dump a deep copy)")
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > max_depth:
                raise YamlRefused(line, f"nested deeper than {max_depth} levels")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1


def load_yaml_strict(text: str, max_depth: int) -> Any:
    """yaml.safe_load, after refusing anchors, aliases and nesting deeper than `max_depth`; duplicate keys are
    refused too. Raises YamlRefused (with `.line`) or yaml.YAMLError."""
    _prescan(text, max_depth)
    return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
