"""VariableLayout and RowLayout: the only index maps of a transcription (eq. 14, 15, 51).

The decision vector stacks one block per node, node-major: for P3 (eq. 51) node ``i`` holds
``q, dq, ddq, a`` (n each), ``c, alpha, dc, dalpha`` (scalars), ``u, u_aux`` (m each), i.e.
``4n + 2m + 4`` numbers. P1 and P2 use the subset ``q, dq, ddq, a, u`` (eq. 14, 15). The held
input (T1, the default) adds ``ddq_left`` (n: the acceleration at the node under the previous
interval's input) and integrator sub-steps add the interior points of the interval ending at the
node (``q_sub, dq_sub, ddq_sub, a_sub``, ``n (substeps - 1)`` each); the transcription lists them.
Constraint rows are grouped in *kinds* (``c_mot``, ``gen_alpha``, ``c_tube``, ...), each with
a number of instances (nodes or intervals) and a row count per instance; rows are laid out
instance-major so that the KKT matrix stays banded. Nothing else computes offsets by hand.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .._typing import IntArray
from ..errors import SettingsError

__all__ = ["VariableLayout", "RowLayout", "RowKind"]


class VariableLayout:
    """Index map of a node-major decision vector.

    Parameters
    ----------
    kinds : sequence of (name, size)
        The per-node block, in order (e.g. ``[("q", 2), ("dq", 2), ..., ("u", 1)]``).
    N : int
        Number of nodes.
    """

    def __init__(self, kinds: Sequence[tuple[str, int]], N: int) -> None:
        if N < 2:
            raise SettingsError(f"a transcription needs at least 2 nodes, got N={N}.")
        names = [k for k, _ in kinds]
        if len(set(names)) != len(names):
            raise SettingsError(f"duplicate variable kinds in {names}.")
        self.kinds: tuple[tuple[str, int], ...] = tuple((k, int(s)) for k, s in kinds)
        self.N = int(N)
        self.block = sum(s for _, s in self.kinds)
        self.size = self.block * self.N
        self._offset: dict[str, int] = {}
        o = 0
        for k, s in self.kinds:
            self._offset[k] = o
            o += s
        self._index: dict[str, IntArray] = {}
        for k, s in self.kinds:
            idx = (np.arange(self.N)[:, None] * self.block + self._offset[k] + np.arange(s)[None, :]).astype(np.int64)
            idx.setflags(write=False)
            self._index[k] = idx

    def __contains__(self, kind: str) -> bool:
        return kind in self._offset

    def size_of(self, kind: str) -> int:
        """Per-node size of a kind."""
        return dict(self.kinds)[kind]

    def index(self, kind: str) -> IntArray:
        """Indices of ``kind`` at every node, shape (N, size) (read-only)."""
        try:
            return self._index[kind]
        except KeyError:
            raise SettingsError(f"no variable kind {kind!r}; have {[k for k, _ in self.kinds]}.") from None

    def at(self, kind: str, node: int) -> IntArray:
        """Indices of ``kind`` at one node."""
        return self.index(kind)[node]

    def kind_of(self) -> list[str]:
        """Kind name of every variable, length ``size``."""
        names: list[str] = []
        for _ in range(self.N):
            for k, s in self.kinds:
                names += [k] * s
        return names

    def shift_map(self) -> IntArray:
        """Source index of each variable when the plan is shifted by one node (last node kept)."""
        src = np.arange(self.size, dtype=np.int64) + self.block
        src[-self.block:] -= self.block
        return src


@dataclass(frozen=True)
class RowKind:
    """A group of constraint rows: ``count`` instances of ``size`` rows each."""

    name: str
    count: int
    size: int
    instance_node: IntArray = field(repr=False)  # node each instance belongs to (for interleaving/shifts)


class RowLayout:
    """Index map of the constraint rows, interleaved by node.

    Each kind declares, per instance, the node it belongs to; rows are ordered by that node
    (then by kind declaration order), which keeps each node's constraints together.
    """

    def __init__(self, kinds: Sequence[tuple[str, int, Sequence[int] | IntArray]]) -> None:
        """``kinds``: (name, rows per instance, node of each instance)."""
        names = [k for k, _, _ in kinds]
        if len(set(names)) != len(names):
            raise SettingsError(f"duplicate row kinds in {names}.")
        entries: list[tuple[int, int, int, int]] = []  # (node, kind order, instance, row in instance)
        self.kinds: dict[str, RowKind] = {}
        for order, (name, size, nodes) in enumerate(kinds):
            nodes_arr = np.asarray(list(nodes), dtype=np.int64)
            self.kinds[name] = RowKind(name, len(nodes_arr), int(size), nodes_arr)
            for inst, node in enumerate(nodes_arr):
                for r in range(size):
                    entries.append((int(node), order, inst, r))
        entries.sort()
        self.size = len(entries)
        self._index: dict[str, IntArray] = {name: np.full((k.count, k.size), -1, dtype=np.int64)
                                            for name, k in self.kinds.items()}
        order_name = {i: n for i, n in enumerate(names)}
        self._kind_of = []
        for row, (_, order, inst, r) in enumerate(entries):
            self._index[order_name[order]][inst, r] = row
            self._kind_of.append(order_name[order])
        for arr in self._index.values():
            arr.setflags(write=False)

    def __contains__(self, kind: str) -> bool:
        return kind in self.kinds

    def index(self, kind: str) -> IntArray:
        """Row indices of ``kind``, shape (count, size)."""
        try:
            return self._index[kind]
        except KeyError:
            raise SettingsError(f"no row kind {kind!r}; have {list(self.kinds)}.") from None

    def kind_of(self) -> list[str]:
        """Kind name of every row."""
        return list(self._kind_of)

    def shift_map(self) -> IntArray:
        """Source row of each row when duals are shifted by one instance.

        The last instance of each kind has no successor: its entry is ``-1`` (its dual is reset to
        zero, which disturbs stationarity at the tail less than duplicating the last multiplier).
        Kinds with a single instance keep their row.
        """
        src = np.arange(self.size, dtype=np.int64)
        for name, k in self.kinds.items():
            idx = self._index[name]
            if k.count > 1:
                src[idx[:-1].ravel()] = idx[1:].ravel()
                src[idx[-1].ravel()] = -1
        return src
