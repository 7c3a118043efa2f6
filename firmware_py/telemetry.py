"""Telemetry for the hot path: a preallocated ring of float64 rows with named columns (SYSTEM.md, real-time
rules: "telemetry goes to a preallocated ring buffer and is written out of the loop").

The loop writes one row per step with :meth:`TelemetryRing.push` (values as arguments, or one array),
:meth:`TelemetryRing.push_row` (a preallocated row array; allocates nothing at all: the row is copied through
memoryviews, the ring indexed by block and row within it, no int objects made) or :meth:`TelemetryRing.row`
(fill the returned view in place). None of them allocates memory that outlives the call. When the ring is
full the oldest row is overwritten; :attr:`TelemetryRing.count` keeps the number of rows ever written and
:attr:`TelemetryRing.overwritten` how many were lost. :meth:`TelemetryRing.snapshot` (allocates; call it out
of the loop) returns the retained rows oldest first.

Not thread-safe: snapshot from the loop's own thread, or after the loop has stopped.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: rows per block of the ring (a row's index within a block is one of CPython's cached small ints)
_BLOCK = 256


class TelemetryRing:
    """Fixed-size ring buffer of telemetry rows.

    Parameters
    ----------
    columns : sequence of str
        Column names, unique and non-empty (e.g. the trace.csv contract ``t, x, y, theta, …``).
    rows : int
        Capacity in rows (e.g. duration [s] × rate [Hz] to keep a whole run).

    Attributes
    ----------
    columns : tuple of str
    data : ndarray, shape (rows, len(columns)), float64
        The storage, in ring order (not time order); use :meth:`snapshot` for time order.
    count : int
        Rows written since construction or :meth:`clear`, including the overwritten ones.
    """

    def __init__(self, columns: Sequence[str], rows: int) -> None:
        cols = tuple(columns)
        if not cols or any(not isinstance(c, str) or not c for c in cols):
            raise ValueError("columns must be a non-empty sequence of non-empty names")
        if len(set(cols)) != len(cols):
            raise ValueError(f"duplicate column names in {cols}")
        if rows < 1:
            raise ValueError(f"rows must be ≥ 1, got {rows}")
        self.columns = cols
        self.data = np.zeros((int(rows), len(cols)))
        self._count = 0.0  # a float: an int above 256 would be a new object on every row
        self._index = {name: j for j, name in enumerate(cols)}
        self._ncols = len(cols)
        # push_row without allocation: rows in blocks of 256, each block one flat memoryview; a row's offsets
        # within its block and the block order are tables of ints made once (an index above 256 computed per
        # row would be a new int object each time)
        nc, n = self._ncols, int(rows)
        nb = -(-n // _BLOCK)
        self._blocks = [memoryview(self.data[b * _BLOCK : (b + 1) * _BLOCK].reshape(-1)) for b in range(nb)]
        self._block_len = [min(_BLOCK, n - b * _BLOCK) for b in range(nb)]
        self._block_next = [*range(1, nb), 0]
        self._starts = [j * nc for j in range(_BLOCK)]
        self._ends = [(j + 1) * nc for j in range(_BLOCK)]
        self._b = 0
        self._s = 0
        self._src: np.ndarray | None = None
        self._src_view: memoryview | None = None

    @property
    def _next(self) -> int:
        """Index of the next row to be written."""
        return self._b * _BLOCK + self._s

    @property
    def count(self) -> int:
        """Rows written since construction or :meth:`clear`, including the overwritten ones."""
        return int(self._count)

    # ---- hot path -------------------------------------------------------------------------------

    def push(self, *values: float | np.ndarray) -> None:
        """Write one row: ``push(v0, v1, …)`` one value per column in column order, or ``push(row)`` with one
        array of ``len(columns)`` values (as :meth:`push_row`)."""
        if len(values) == 1 and isinstance(values[0], np.ndarray):
            self.push_row(values[0])
            return
        if len(values) != self._ncols:
            raise ValueError(f"push needs {self._ncols} values ({', '.join(self.columns)}), got {len(values)}")
        self.data[self._next] = values
        self._advance()

    def push_row(self, values: np.ndarray) -> None:
        """Write one row from a preallocated array of ``len(columns)`` floats (copied).

        Pass the same array every time to allocate nothing (its memoryview is made once); a C-contiguous
        float64 array is copied byte for byte, anything else through numpy.
        """
        if values is not self._src:
            if len(values) != self._ncols:  # numpy would broadcast a 1-element array over the row
                raise ValueError(f"a row has {self._ncols} values ({', '.join(self.columns)}), got {len(values)}")
            self._src = values
            ok = isinstance(values, np.ndarray) and values.dtype == np.float64 and values.flags.c_contiguous
            self._src_view = memoryview(values) if ok else None
        view = self._src_view
        if view is not None:
            j = self._s
            self._blocks[self._b][self._starts[j] : self._ends[j]] = view
        else:
            self.data[self._next] = values
        self._advance()

    def row(self) -> np.ndarray:
        """Claim the next row and return it as a writable view; fill it before the next claim.

        The claimed row counts as written (it holds the overwritten row's old values until filled).
        """
        view = self.data[self._next]
        self._advance()
        return view

    def _advance(self) -> None:
        self._count += 1.0
        j = self._s + 1
        b = self._b
        if j == self._block_len[b]:
            j = 0
            self._b = self._block_next[b]
        self._s = j

    # ---- out of the loop ------------------------------------------------------------------------

    @property
    def capacity(self) -> int:
        """Number of rows the ring holds."""
        return self.data.shape[0]

    @property
    def overwritten(self) -> int:
        """Rows lost to wrap-around (oldest first)."""
        return max(0, self.count - self.capacity)

    def __len__(self) -> int:
        """Rows currently retained, min(count, capacity)."""
        return min(self.count, self.capacity)

    def index(self, name: str) -> int:
        """Column index of ``name`` (KeyError if unknown)."""
        return self._index[name]

    def snapshot(self, columns: Sequence[str] | None = None) -> np.ndarray:
        """Copy of the retained rows, oldest first; optionally only the named columns, in that order.

        Returns
        -------
        ndarray, shape (len(self), n_columns)
        """
        cols = None if columns is None else [self._index[c] for c in columns]
        if self.count <= self.capacity:
            out = self.data[: self.count]
        else:  # full: the oldest row is the next one to be overwritten
            out = np.concatenate((self.data[self._next :], self.data[: self._next]))
        return out.copy() if cols is None else out[:, cols].copy()

    def since(self, count: int, columns: Sequence[int] | None = None) -> np.ndarray:
        """Copy of the rows written since the ring's ``count`` was ``count`` (at most the retained ones), oldest
        first; optionally only the column indices given. For a monitor in another thread: a row being written
        meanwhile may be read half-updated (fine for a status line, not for results)."""
        end = self.count
        n = min(max(0, end - count), self.capacity)
        if n == 0:
            return np.zeros((0, self._ncols if columns is None else len(columns)))
        cap = self.capacity
        idx = (np.arange(end - n, end) % cap)
        rows = self.data[idx]
        return rows if columns is None else rows[:, list(columns)]

    def as_dict(self) -> dict[str, np.ndarray]:
        """Retained rows as {column name: 1-D array}, oldest first."""
        snap = self.snapshot()
        return {name: snap[:, j] for j, name in enumerate(self.columns)}

    def write_csv(self, path: str | Path) -> None:
        """Write the retained rows, oldest first, as CSV with a header row of the column names."""
        np.savetxt(path, self.snapshot(), delimiter=",", header=",".join(self.columns), comments="", fmt="%.9g")

    def clear(self) -> None:
        """Forget all rows (the storage is kept)."""
        self._count = 0.0
        self._b = self._s = 0
