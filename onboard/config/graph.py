"""Communication graph of the team (paper §II-A, docs/design.md §5).

The graph is undirected: robot i exchanges its consensus vector with every
neighbour j ∈ N_i. Edges are normalised to ``(i, j)`` with ``i < j`` and sorted,
so every agent derives the same edge list from the same configuration (the
consensus message's team hash covers it).

This module takes plain arguments and imports the configuration types only
for type checking, so :mod:`onboard.config` can delegate to it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from onboard.config.schema import GraphConfig

Edge = tuple[int, int]


def graph_edges(graph: GraphConfig, n: int) -> tuple[Edge, ...]:
    """Undirected edges of ``graph`` over robots 0..n−1, each ``(i, j)`` with i < j, sorted.

    ``complete``: every pair; ``ring``: i — i+1 (mod n), needs n ≥ 3;
    ``line``: i — i+1; ``edges``: the explicit list, normalised and de-duplicated.
    Raises ValueError on an unknown kind, a ring of fewer than 3 robots, or an
    explicit edge that is a self-loop or names a robot outside 0..n−1.
    """
    if n < 0:
        raise ValueError(f"number of robots must be >= 0, got {n}")
    if graph.kind == "complete":
        return tuple((i, j) for i in range(n) for j in range(i + 1, n))
    if graph.kind == "line":
        return tuple((i, i + 1) for i in range(n - 1))
    if graph.kind == "ring":
        if n < 3:
            raise ValueError(f"a ring needs at least 3 robots, got {n}")
        return normalise_edges(((i, (i + 1) % n) for i in range(n)), n)
    if graph.kind == "edges":
        return normalise_edges(graph.edges, n)
    raise ValueError(f"unknown graph kind {graph.kind!r}")


def normalise_edges(edges: Iterable[Edge], n: int) -> tuple[Edge, ...]:
    """Edges as sorted, de-duplicated ``(i, j)`` pairs with i < j.

    Raises ValueError on a self-loop or an index outside 0..n−1.
    """
    out: set[Edge] = set()
    for i, j in edges:
        if i == j:
            raise ValueError(f"self-loop ({i}, {j})")
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge ({i}, {j}) names a robot outside 0..{n - 1}")
        out.add((min(i, j), max(i, j)))
    return tuple(sorted(out))


def neighbours(edges: Iterable[Edge], n: int) -> tuple[tuple[int, ...], ...]:
    """N_i for every robot i = 0..n−1, each sorted ascending."""
    adjacent: list[set[int]] = [set() for _ in range(n)]
    for i, j in edges:
        adjacent[i].add(j)
        adjacent[j].add(i)
    return tuple(tuple(sorted(a)) for a in adjacent)


def reachable(edges: Iterable[Edge], n: int, start: int = 0) -> frozenset[int]:
    """Robots reachable from ``start`` (including itself); empty when n == 0."""
    if n == 0:
        return frozenset()
    adjacent = neighbours(edges, n)
    seen = {start}
    frontier = [start]
    while frontier:
        for j in adjacent[frontier.pop()]:
            if j not in seen:
                seen.add(j)
                frontier.append(j)
    return frozenset(seen)


def is_connected(edges: Iterable[Edge], n: int) -> bool:
    """Whether every robot can reach every other (true for n ≤ 1)."""
    return len(reachable(edges, n)) == n
