"""CasADi Functions on column-batched numpy arrays, evaluated straight into numpy memory.

Calling a CasADi Function of column-vector inputs on ``(rows, m)`` arrays evaluates it
column by column, but turning the resulting DM back into numpy (``np.asarray(f(y))``) can
cost more than the evaluation, twice as much for a sparse Jacobian. :class:`ColumnFunction`
returns the same arrays (values and C-order layout) through a ``FunctionBuffer`` of
``f.map(k)`` that writes into numpy arrays. The ``m`` columns are cut into power-of-two chunks
(at most :data:`MAX_CHUNK` columns each), so that a few maps, built once per Function, serve
every ``m``: ``solve_bvp`` changes the mesh size at every refinement.

:func:`column_function` gives the (cached) ColumnFunction of a Function.
"""

from __future__ import annotations

import threading
import weakref

import casadi as ca
import numpy as np

__all__ = ["MAX_CHUNK", "ColumnFunction", "column_function"]

#: The largest map, in columns; a batch of more columns takes several chunks of this size.
MAX_CHUNK = 1024


def _chunks(m: int) -> list[int]:
    """Chunk sizes, powers of two in decreasing order, that add up to ``m``."""
    full, rest = divmod(m, MAX_CHUNK)
    return [MAX_CHUNK] * full + [1 << b for b in range(MAX_CHUNK.bit_length() - 1, -1, -1) if rest >> b & 1]


class ColumnFunction:
    """``f`` on column-batched numpy arrays: ``np.asarray(f(*args), dtype=float)`` per output, faster.

    Parameters
    ----------
    f : casadi.Function
        With dense column-vector inputs (any other Function takes the plain path).
    outputs : sequence of int, optional
        The outputs to compute (default all); the others are not evaluated.

    Notes
    -----
    A call takes one array per input, shape ``(rows, m)`` or ``(rows, 1)`` (a column shared by
    all ``m`` evaluations, as CasADi repeats it; scalars and 1-D arrays are columns). It returns
    what the plain call ``np.asarray(f(*args), dtype=float)`` returns, bit for bit: per output
    of shape ``(r, c)`` a C-ordered ``(r, c * m)`` array, alone for a single output, else a
    tuple (of the selected ``outputs``). Arguments that are not numeric arrays of these shapes,
    ``m = 0`` and a failed evaluation take the plain path (so raise what it raises), and so does
    a call while another one (in another thread) runs.

    Each output is written node-major (evaluation ``j``'s dense ``r x c`` block, row-major, at
    ``[j]`` of an ``(m, r, c)`` array: the map of ``densify(out.T)``), then copied into
    the C-ordered result.
    """

    #: False: every call takes the plain path (for comparisons).
    enabled = True

    def __init__(self, f: ca.Function, outputs=None):
        self.f = f
        self.outputs = tuple(range(f.n_out())) if outputs is None else tuple(int(i) for i in outputs)
        self._rows = [f.size1_in(i) for i in range(f.n_in())]
        self._out = [f.size_out(i) for i in self.outputs]
        self._fast = all(f.sparsity_in(i).is_dense() and f.size2_in(i) == 1 for i in range(f.n_in()))
        self._g = None
        if self._fast:
            sym = ca.SX if f.is_a("SXFunction") else ca.MX
            args = [sym.sym(f"in{i}", f.sparsity_in(i)) for i in range(f.n_in())]
            res = f.call(args)
            self._g = ca.Function(f.name() + "_rows", args, [ca.densify(res[i].T) for i in self.outputs])
        self._buffers: dict[tuple[int, tuple[int, ...]], tuple] = {}
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"ColumnFunction({self.f.name()!r})"

    def _plain(self, *args):
        res = self.f(*args)
        res = [res] if self.f.n_out() == 1 else res
        out = tuple(np.asarray(res[i], dtype=float) for i in self.outputs)
        return out[0] if len(out) == 1 else out

    def _buffer(self, k: int, shared: tuple[int, ...]):
        """The (FunctionBuffer, evaluate) pair of the map over ``k`` columns, ``shared`` inputs not mapped."""
        key = (k, shared if k > 1 else ())
        if key not in self._buffers:
            g = self._g if k == 1 else self._g.map(f"{self._g.name()}_map{k}", "serial", k, list(shared), [], {})
            self._buffers[key] = g.buffer()
        return self._buffers[key]

    def _evaluate(self, m: int, shared: tuple[int, ...], inputs: list, nodes: list) -> bool:
        """Evaluate the ``m`` columns of ``inputs`` into ``nodes`` chunk by chunk; False if one
        failed or another call (another thread's, a nested one) holds the buffers."""
        # the buffers keep the pointers bound to them: bind and evaluate under the lock, always both
        if not self._lock.acquire(blocking=False):
            return False
        try:
            start = 0
            for k in _chunks(m):
                buffer, evaluate = self._buffer(k, shared)
                for i, a in enumerate(inputs):
                    buffer.set_arg(i, memoryview(a if i in shared else a[start:start + k]))
                for i, node in enumerate(nodes):
                    buffer.set_res(i, memoryview(node[start:start + k]))
                evaluate()
                if buffer.ret() != 0:
                    return False
                start += k
            return True
        finally:
            self._lock.release()

    def __call__(self, *args):
        if not (self.enabled and self._fast) or len(args) != len(self._rows):
            return self._plain(*args)
        arrays = []
        for a, rows in zip(args, self._rows):
            try:
                a = np.asarray(a, dtype=float)
            except (TypeError, ValueError):
                return self._plain(*args)
            a = a.reshape(-1, 1) if a.ndim < 2 else a
            if a.ndim != 2 or a.shape[0] != rows:
                return self._plain(*args)
            arrays.append(a)
        m = max(a.shape[1] for a in arrays)
        if m == 0 or any(a.shape[1] not in (1, m) for a in arrays):
            return self._plain(*args)
        shared = tuple(i for i, a in enumerate(arrays) if a.shape[1] == 1) if m > 1 else ()
        inputs = [np.ascontiguousarray(a.T) for a in arrays]  # column-major: one row per evaluation
        nodes = [np.empty((m, r, c)) for r, c in self._out]
        if not self._evaluate(m, shared, inputs, nodes):
            return self._plain(*args)
        out = [np.ascontiguousarray(node.transpose(1, 0, 2)).reshape(r, m * c)
               for node, (r, c) in zip(nodes, self._out)]
        return out[0] if len(out) == 1 else tuple(out)


#: Function -> {outputs: ColumnFunction}
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def column_function(f: ca.Function, outputs=None) -> ColumnFunction:
    """The :class:`ColumnFunction` of ``f`` (and ``outputs``), built once while ``f`` lives, so that
    its maps are reused."""
    key = None if outputs is None else tuple(int(i) for i in outputs)
    # the values hold a copy of f (the same CasADi function), not f itself: a value that held
    # its weak key would keep the entry alive for good
    cache = _CACHE.setdefault(f, {})
    if key not in cache:
        cache[key] = ColumnFunction(ca.Function(f), key)
    return cache[key]
