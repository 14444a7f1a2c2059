"""
The head's training columns, held in memory or in files, and read a window at a time.

:func:`~wta_pruner.workbench.em_fit.fit_head` computes the features, log-weights and
targets of its training set chunk by chunk. When the set fits in the memory a fit may
take, the columns stay in memory and every epoch visits the rows in one permutation.
When it does not, they go to raw files, and an epoch visits blocks of consecutive rows
in a permuted order, a window of blocks at a time, with the rows of each window
permuted; a file is read with ``np.fromfile``, not mapped, so what the trainer holds is
one window, not what the page cache keeps of the files. Both orders come from the
seed's generator alone, so one seed and one memory limit give one head. Numpy only.
"""

import ctypes
import ctypes.util
import os
from typing import Iterator, Optional

import numpy as np

# Rows per block of the windowed order: small enough that a window mixes many parts of
# the set (logs are stored in order, so neighbouring rows are one scene), large enough
# that a block is one read of a few hundred kB.
BLOCK_ROWS = 256
# What a fit's working arrays take over the forecasts, or the training columns, they
# are made from (measured, docs/performance.md): a chunk's features, likelihoods and
# selections; a window's copies for the feature set and the head's hidden activations
# over validation rows. A chunk or window is this many times smaller than the limit.
WORKING_FACTOR = 8
_LIBC = []  # glibc, loaded on first use; empty: not loaded yet; [None]: not there


def release_free_memory() -> None:
    """
    Hand the heap's free pages back to the system (glibc's ``malloc_trim``).

    A fit's chunks and windows allocate and free arrays of a few MB to tens of MB; glibc
    serves those from its heap once the first large ones are freed (its mmap threshold
    rises), and keeps the freed pages, so the process's resident memory grew by about
    2 kB per forecast of the set with no array alive to show for it. Called after each
    chunk and window; does nothing where there is no glibc.
    """
    if not _LIBC:
        name = ctypes.util.find_library('c')
        try:
            _LIBC.append(ctypes.CDLL(name) if name else None)
        except OSError:
            _LIBC.append(None)
    libc = _LIBC[0]
    if libc is not None and hasattr(libc, 'malloc_trim'):
        libc.malloc_trim(0)


class ColumnStore:
    """
    Named columns of one row count, appended a chunk of rows at a time.

    ``folder`` None keeps them in memory; else each column is a raw file in ``folder``.
    """

    def __init__(self, folder: Optional[str] = None) -> None:
        self.folder = folder
        self._parts = {}  # in memory: name -> [arrays], joined on first read
        self._layout = {}  # name -> (dtype, shape of one row)
        self._rows = {}
        if folder is not None:
            os.makedirs(folder, exist_ok=True)

    def _path(self, name: str) -> str:
        return os.path.join(self.folder, f'{name}.bin')

    def append(self, name: str, array: np.ndarray) -> None:
        """Add rows to column ``name`` (every append of a name has one dtype and row shape)."""
        array = np.ascontiguousarray(array)
        layout = (array.dtype, array.shape[1:])
        if self._layout.setdefault(name, layout) != layout:
            raise ValueError(f'column {name}: rows of {layout}, stored {self._layout[name]}')
        self._rows[name] = self._rows.get(name, 0) + len(array)
        if self.folder is None:
            self._parts.setdefault(name, []).append(array)
        else:
            with open(self._path(name), 'ab') as stream:
                array.tofile(stream)

    def __len__(self) -> int:
        """Count the rows (of the first column)."""
        return next(iter(self._rows.values()), 0)

    def whole(self, name: str) -> np.ndarray:
        """Return all of column ``name`` (in memory: one array, kept; in files: read)."""
        if self.folder is not None:
            return self.read(name, [(0, self._rows[name])])
        parts = self._parts[name]
        if len(parts) > 1:
            parts[:] = [np.concatenate(parts)]
        return parts[0]

    def read(self, name: str, ranges) -> np.ndarray:
        """Return the rows of column ``name`` in ``ranges`` [(start, stop)], in that order."""
        dtype, row_shape = self._layout[name]
        if self.folder is None:
            whole = self.whole(name)
            if len(ranges) == 1 and ranges[0] == (0, len(whole)):
                return whole
            return np.concatenate([whole[start:stop] for start, stop in ranges])
        row_items = int(np.prod(row_shape, dtype=np.int64))
        parts = []
        with open(self._path(name), 'rb') as stream:
            for start, stop in ranges:
                stream.seek(start * row_items * dtype.itemsize)
                parts.append(np.fromfile(stream, dtype=dtype, count=(stop - start) * row_items))
        rows = np.concatenate(parts) if len(parts) > 1 else parts[0]
        return rows.reshape((-1,) + tuple(row_shape))

    def row_bytes(self) -> int:
        """Bytes of one row over every column."""
        return int(sum(dtype.itemsize * np.prod(shape, dtype=np.int64)
                       for dtype, shape in self._layout.values()))


def epoch_windows(rng: np.random.Generator, num_rows: int, window_rows: int,
                  block_rows: int = BLOCK_ROWS) -> Iterator[tuple]:
    """
    Yield one epoch's visit of ``num_rows`` rows: (ranges, order) per window.

    ``ranges`` [(start, stop)] are the rows a window reads, ``order`` the permutation of
    its rows (indices into the rows of ``ranges`` in turn). When every row fits in one
    window, that is one permutation of all rows, ``rng.permutation(num_rows)``; else the
    blocks of ``block_rows`` are permuted and taken ``window_rows // block_rows`` at a
    time (at least one). Every row is visited once per epoch either way.
    """
    if num_rows <= window_rows:
        yield [(0, num_rows)], rng.permutation(num_rows)
        return
    blocks = rng.permutation(-(-num_rows // block_rows))
    per_window = max(1, window_rows // block_rows)
    for first in range(0, len(blocks), per_window):
        ranges = [(int(b) * block_rows, min(num_rows, (int(b) + 1) * block_rows))
                  for b in blocks[first:first + per_window]]
        yield ranges, rng.permutation(sum(stop - start for start, stop in ranges))
        release_free_memory()  # what the windows before this one made is freed


def sequential_windows(num_rows: int, window_rows: int) -> list:
    """Return the windows [(start, stop)] that read ``num_rows`` in order."""
    return [(start, min(num_rows, start + window_rows))
            for start in range(0, num_rows, max(1, window_rows))] or [(0, 0)]
