"""What each node of a tree may do on the blackboard: the keys its clients read and write.

Read off the nodes' blackboard clients, so it shows what the leaves declared (and what py_trees
enforces), not what the code happens to touch. `cell tree --blackboard` prints it beside the
tree; tests/test_blackboard.py checks it against what a cycle on the sim cell touches.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import py_trees
from py_trees.behaviour import Behaviour


@dataclass(frozen=True)
class NodeAccess:
    """One node: `reads` it may only read, `writes` it may write (and read)."""

    node: Behaviour
    depth: int
    reads: tuple[str, ...]
    writes: tuple[str, ...]

    @property
    def is_leaf(self) -> bool:
        return not self.node.children


def node_access(root: Behaviour) -> list[NodeAccess]:
    """Every node of the tree below `root`, depth first in tree order, with its declared keys."""

    def walk(node: Behaviour, depth: int) -> Iterator[NodeAccess]:
        writes = {k for c in node.blackboards for k in c.write | c.exclusive}
        reads = {k for c in node.blackboards for k in c.read} - writes
        yield NodeAccess(node, depth, tuple(sorted(reads)), tuple(sorted(writes)))
        for child in node.children:
            yield from walk(child, depth + 1)

    return list(walk(root, 0))


def _kind(node: Behaviour) -> str:
    """The key of `node`'s symbol in py_trees.display's symbol tables (as its text trees use)."""
    if isinstance(node, py_trees.composites.Parallel):
        return "parallel"
    if isinstance(node, py_trees.decorators.Decorator):
        return "decorator"
    if isinstance(node, py_trees.composites.Sequence):
        return "sequence_with_memory" if node.memory else "sequence_without_memory"
    if isinstance(node, py_trees.composites.Selector):
        return "selector_with_memory" if node.memory else "selector_without_memory"
    return "behaviour"


def access_tree(root: Behaviour, *, unicode: bool = False) -> str:
    """The tree as `cell tree` draws it, each leaf (and each other node with a blackboard client)
    followed by `reads: …  writes: …` ("-" for none)."""
    symbols = py_trees.display.unicode_symbols if unicode else py_trees.display.ascii_symbols
    lines = []
    for na in node_access(root):
        line = f"{'    ' * na.depth}{symbols[_kind(na.node)]} {na.node.name}"
        if na.is_leaf or na.reads or na.writes:
            line += f"    reads: {', '.join(na.reads) or '-'}  writes: {', '.join(na.writes) or '-'}"
        lines.append(line)
    return "\n".join(lines) + "\n"
