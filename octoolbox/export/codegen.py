"""C code of an exported controller: generate, compile, load, time.

:func:`generate_c` writes the C source and header of a CasADi Function (``Function``'s code
generator), compiles them with the system C compiler into a shared library, and writes and
compiles a small C harness (``main.c``) that calls the generated function in a loop and
prints its per-call latency. :class:`ExportedController` calls the shared library from Python
through ``ctypes`` with buffers allocated once.

The generated C API (CasADi's, for a Function named ``NAME`` with one input and one output)::

    #include "NAME.h"
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    NAME_work(&sz_arg, &sz_res, &sz_iw, &sz_w);      /* work sizes, once */
    const casadi_real* arg[sz_arg] = {x};            /* x: nx doubles    */
    casadi_real* res[sz_res] = {u};                  /* u: nu doubles    */
    NAME(arg, res, iw, w, 0);                        /* returns 0        */

``casadi_real`` is ``double`` and ``casadi_int`` is ``long long int``. The function allocates
nothing, has no state (``mem`` is ignored) and is safe to call from several threads with
separate ``iw``/``w``.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from ..validation import check_state
from ..exceptions import ArtifactError

__all__ = ["ExportedController", "GeneratedC", "HarnessTiming", "generate_c"]

_CODEGEN_OPTIONS = {"with_header": True, "casadi_real": "double", "casadi_int": "long long int"}


def _compiler(compiler: str | None) -> str:
    candidates = [compiler] if compiler else [os.environ.get("CC"), "cc", "gcc", "clang"]
    for name in candidates:
        if name and shutil.which(name):
            return shutil.which(name)
    raise RuntimeError(
        f"generate_c: no C compiler found (tried {[c for c in candidates if c]}); install gcc or clang, "
        "or pass compiler=PATH (the generated C source is written anyway)"
    )


def _run(command: list[str], cwd: Path) -> None:
    proc = subprocess.run(command, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        detail = (proc.stderr or proc.stdout).strip().splitlines()
        raise RuntimeError(
            f"generate_c: compiling failed ({' '.join(command)}): {detail[0] if detail else f'exit status {proc.returncode}'}"
        )


def _c_array(values) -> str:
    return "{" + ", ".join(repr(float(v)) for v in values) + "}"


_HARNESS = r"""/* Latency harness for the generated controller NAME (written by octoolbox).
 *
 *   ./harness [CALLS]          time CALLS calls (default 100000) on states cycling through
 *                              POOL pseudo-random states in the box X_LOW..X_HIGH
 *   ./harness --eval x1 ... xn print u for one state, one entry per line (%.17g)
 *
 * Build: cc -O3 main.c NAME.c -o harness -lm
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "NAME.h"

#define NX @NX@
#define NU @NU@
#define POOL 1024

static const double X_LOW[NX] = @XLOW@;
static const double X_HIGH[NX] = @XHIGH@;

static double now_ns(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return 1e9 * (double)ts.tv_sec + (double)ts.tv_nsec;
}

static int cmp_double(const void* a, const void* b) {
  double x = *(const double*)a, y = *(const double*)b;
  return (x > y) - (x < y);
}

int main(int argc, char** argv) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  NAME_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const casadi_real** arg = malloc(sizeof(casadi_real*) * (sz_arg > 0 ? sz_arg : 1));
  casadi_real** res = malloc(sizeof(casadi_real*) * (sz_res > 0 ? sz_res : 1));
  casadi_int* iw = malloc(sizeof(casadi_int) * (sz_iw > 0 ? sz_iw : 1));
  casadi_real* w = malloc(sizeof(casadi_real) * (sz_w > 0 ? sz_w : 1));
  static double u[NU];
  static double pool[POOL * NX];
  for (casadi_int i = 0; i < sz_arg; ++i) arg[i] = 0;
  for (casadi_int i = 0; i < sz_res; ++i) res[i] = 0;
  res[0] = u;

  if (argc > 1 && strcmp(argv[1], "--eval") == 0) {
    static double x[NX];
    if (argc != 2 + NX) {
      fprintf(stderr, "harness: --eval needs %d numbers, got %d\n", NX, argc - 2);
      return 2;
    }
    for (int i = 0; i < NX; ++i) x[i] = strtod(argv[2 + i], 0);
    arg[0] = x;
    if (NAME(arg, res, iw, w, 0)) return 1;
    for (int i = 0; i < NU; ++i) printf("%.17g\n", u[i]);
    return 0;
  }

  long calls = argc > 1 ? atol(argv[1]) : 100000;
  if (calls < 1) calls = 1;
  unsigned long long seed = 88172645463325252ULL;
  for (int k = 0; k < POOL * NX; ++k) {
    seed ^= seed << 13; seed ^= seed >> 7; seed ^= seed << 17;  /* xorshift64 */
    double frac = (double)(seed >> 11) / 9007199254740992.0;
    int i = k % NX;
    pool[k] = X_LOW[i] + (X_HIGH[i] - X_LOW[i]) * frac;
  }
  double* per_call = malloc(sizeof(double) * calls);
  double* clock_cost = malloc(sizeof(double) * calls);
  volatile double sink = 0.0;
  for (long k = 0; k < 10000; ++k) {  /* warm up caches and branch predictors */
    arg[0] = pool + NX * (k % POOL);
    NAME(arg, res, iw, w, 0);
    sink += u[0];
  }
  for (long k = 0; k < calls; ++k) {
    arg[0] = pool + NX * (k % POOL);
    double t0 = now_ns();
    NAME(arg, res, iw, w, 0);
    double t1 = now_ns();
    per_call[k] = t1 - t0;
    sink += u[0];
  }
  for (long k = 0; k < calls; ++k) {
    double t0 = now_ns();
    double t1 = now_ns();
    clock_cost[k] = t1 - t0;
  }
  double t0 = now_ns();
  for (long k = 0; k < calls; ++k) {
    arg[0] = pool + NX * (k % POOL);
    NAME(arg, res, iw, w, 0);
    sink += u[0];
  }
  double loop_ns = (now_ns() - t0) / (double)calls;
  qsort(per_call, calls, sizeof(double), cmp_double);
  qsort(clock_cost, calls, sizeof(double), cmp_double);
  printf("calls %ld median_ns %.1f p90_ns %.1f loop_mean_ns %.1f clock_overhead_ns %.1f\n", calls,
         per_call[calls / 2], per_call[(long)(0.9 * (calls - 1))], loop_ns, clock_cost[calls / 2]);
  free(per_call); free(clock_cost); free(arg); free(res); free(iw); free(w);
  return sink == 12345.678 ? 3 : 0;
}
"""


@dataclass(frozen=True)
class HarnessTiming:
    """Per-call latency of the generated function, measured by the C harness.

    Attributes
    ----------
    calls : int
        Calls timed.
    median_ns, p90_ns : float
        Median and 90th percentile of the individually timed calls (each timing includes one
        ``clock_gettime`` pair, see ``clock_overhead_ns``).
    loop_mean_ns : float
        Mean per call of an untimed tight loop of ``calls`` calls.
    clock_overhead_ns : float
        Median cost of one empty ``clock_gettime`` pair.
    """

    calls: int
    median_ns: float
    p90_ns: float
    loop_mean_ns: float
    clock_overhead_ns: float


@dataclass(frozen=True)
class GeneratedC:
    """The files written by :func:`generate_c`.

    Attributes
    ----------
    name : str
        The C symbol of the function (the CasADi Function's name).
    directory, source, header, library, harness_source, harness : Path
        The output folder, ``NAME.c``, ``NAME.h``, ``libNAME.so``, ``main.c`` and the compiled
        harness executable.
    nx, nu : int
    """

    name: str
    directory: Path
    source: Path
    header: Path
    library: Path
    harness_source: Path
    harness: Path
    nx: int
    nu: int

    def load(self) -> "ExportedController":
        """The shared library as a Python controller ``u = controller(x)``."""
        return ExportedController(self.library, name=self.name)

    def run_harness(self, calls: int = 100_000) -> HarnessTiming:
        """Run the C harness on ``calls`` calls and parse its line of timings."""
        proc = subprocess.run([str(self.harness), str(int(calls))], capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"harness {str(self.harness)!r} failed (exit status {proc.returncode}): {proc.stderr.strip()}")
        fields = proc.stdout.split()
        values = dict(zip(fields[0::2], fields[1::2]))
        return HarnessTiming(calls=int(values["calls"]), median_ns=float(values["median_ns"]),
                             p90_ns=float(values["p90_ns"]), loop_mean_ns=float(values["loop_mean_ns"]),
                             clock_overhead_ns=float(values["clock_overhead_ns"]))

    def harness_eval(self, x) -> np.ndarray:
        """``u`` at one state, computed by the compiled harness (``./harness --eval``)."""
        x = np.asarray(x, dtype=float).reshape(self.nx)
        proc = subprocess.run([str(self.harness), "--eval", *[repr(float(v)) for v in x]],
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"harness {str(self.harness)!r} failed (exit status {proc.returncode}): {proc.stderr.strip()}")
        return np.array([float(v) for v in proc.stdout.split()])


def generate_c(function: ca.Function, out_dir, *, compiler: str | None = None, flags=("-O3",),
               harness_box=None) -> GeneratedC:
    """Generate, compile and load-check the C code of a CasADi Function ``x -> u``.

    Writes ``NAME.c`` and ``NAME.h`` (CasADi's code generator, ``casadi_real = double``,
    ``casadi_int = long long int``), compiles ``libNAME.so`` (``CC -O3 -shared -fPIC``), writes
    ``main.c`` (the latency harness) and compiles it with the generated source into
    ``harness``. ``NAME`` is ``function.name()``.

    Parameters
    ----------
    function : casadi.Function
        One dense input (nx x 1) and one dense output (nu x 1), such as
        :func:`controller_function` returns; it must code-generate (``SX`` or ``MX`` of
        code-generating nodes).
    out_dir : str or Path
        Created if missing; existing files of the same names are overwritten.
    compiler : str, optional
        The C compiler; default ``$CC``, then ``cc``, ``gcc``, ``clang``.
    flags : sequence of str
        Optimisation flags (default ``-O3``).
    harness_box : (low, high), optional
        Box of the states the harness cycles through (default ``[-1, 1]^nx``).

    Returns
    -------
    GeneratedC

    Raises
    ------
    ValueError
        The function has not exactly one input and one output, or they are not column vectors.
    RuntimeError
        No C compiler, or compiling failed (the message gives the compiler's first error line).
    """
    if not isinstance(function, ca.Function):
        raise TypeError(f"function: expected a casadi.Function, got {type(function).__name__}")
    if function.n_in() != 1 or function.n_out() != 1 or function.size2_in(0) != 1 or function.size2_out(0) != 1:
        raise ValueError(
            f"function: expected one column-vector input x and one column-vector output u, got {function}"
        )
    name = function.name()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
        raise ValueError(f"function: its name {name!r} must be a C identifier; rename it with Function(name, ...)")
    nx, nu = function.size1_in(0), function.size1_out(0)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cc = _compiler(compiler)
    generator = ca.CodeGenerator(f"{name}.c", dict(_CODEGEN_OPTIONS))
    generator.add(function)
    generator.generate(str(out) + os.sep)
    source, header = out / f"{name}.c", out / f"{name}.h"
    library = out / f"lib{name}.so"
    _run([cc, *flags, "-shared", "-fPIC", source.name, "-o", library.name, "-lm"], out)
    low, high = (-np.ones(nx), np.ones(nx)) if harness_box is None else harness_box
    low = np.broadcast_to(np.asarray(low, dtype=float), (nx,))
    high = np.broadcast_to(np.asarray(high, dtype=float), (nx,))
    text = (_HARNESS.replace("NAME", name).replace("@NX@", str(nx)).replace("@NU@", str(nu))
            .replace("@XLOW@", _c_array(low)).replace("@XHIGH@", _c_array(high)))
    harness_source = out / "main.c"
    harness_source.write_text(text)
    harness = out / "harness"
    _run([cc, *flags, "main.c", source.name, "-o", harness.name, "-lm"], out)
    return GeneratedC(name=name, directory=out, source=source, header=header, library=library,
                      harness_source=harness_source, harness=harness, nx=nx, nu=nu)


class ExportedController:
    """``u = controller(x)`` by the compiled shared library of :func:`generate_c`.

    The library is loaded with ``ctypes``; the state, input and work buffers are allocated
    once, so a call copies ``x`` in, calls the C function and copies ``u`` out.

    Parameters
    ----------
    library : str or Path
        ``libNAME.so`` written by :func:`generate_c`.
    name : str, optional
        The function's C symbol (default: ``NAME`` from ``libNAME.so``).

    Attributes
    ----------
    nx, nu : int

    Raises
    ------
    ArtifactError
        The library is missing, cannot be loaded, or does not define ``NAME``.

    Notes
    -----
    One instance owns one set of buffers: give each thread its own instance. The dynamic
    loader caches a library by path, so a library rewritten at the same path is not
    reloaded within one process; generate into a new folder instead.
    """

    def __init__(self, library, *, name: str | None = None):
        path = Path(library)
        if name is None:
            name = path.stem[3:] if path.stem.startswith("lib") else path.stem
        if not path.is_file():
            raise ArtifactError(f"library {str(path)!r} does not exist; write it with octoolbox.export.generate_c")
        try:
            lib = ctypes.CDLL(str(path.resolve()))
            fn = getattr(lib, name)
            work = getattr(lib, f"{name}_work")
            sparsity_in = getattr(lib, f"{name}_sparsity_in")
            sparsity_out = getattr(lib, f"{name}_sparsity_out")
        except (OSError, AttributeError) as exc:
            raise ArtifactError(f"library {str(path)!r}: cannot load the generated function {name!r} ({exc})") from None
        c_int64 = ctypes.c_longlong
        sparsity_in.restype = sparsity_out.restype = ctypes.POINTER(c_int64)
        sparsity_in.argtypes = sparsity_out.argtypes = [c_int64]

        def dense_rows(sp, what):
            # CasADi's compressed sparsity: (nrow, ncol, 1) when dense, else (nrow, ncol, colind..., row...).
            nrow, ncol = sp[0], sp[1]
            if ncol != 1 or not (sp[2] == 1 or sp[3] == nrow):
                raise ArtifactError(f"library {str(path)!r}: {what} of {name!r} is not a dense column vector")
            return int(nrow)

        self.nx = dense_rows(sparsity_in(0), "the input")
        self.nu = dense_rows(sparsity_out(0), "the output")
        sizes = [c_int64() for _ in range(4)]
        work.argtypes = [ctypes.POINTER(c_int64)] * 4
        work(*sizes)
        sz_arg, sz_res, sz_iw, sz_w = (max(int(s.value), 1) for s in sizes)
        self._x = np.zeros(self.nx)
        self._u = np.zeros(self.nu)
        self._arg = (ctypes.c_void_p * sz_arg)()
        self._res = (ctypes.c_void_p * sz_res)()
        self._arg[0] = self._x.ctypes.data
        self._res[0] = self._u.ctypes.data
        self._iw = (c_int64 * sz_iw)()
        self._w = (ctypes.c_double * sz_w)()
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._lib, self._fn = lib, fn
        self._call_args = (ctypes.addressof(self._arg), ctypes.addressof(self._res), ctypes.addressof(self._iw),
                           ctypes.addressof(self._w), 0)
        self.name, self.library = name, path

    def __call__(self, x) -> np.ndarray:
        """The input ``u``, shape (nu,), at the state ``x``, shape (nx,).

        Raises
        ------
        ValueError
            ``x`` has the wrong size or contains NaN or inf, or the co-state overflowed at
            ``x`` (the C function then returns NaN).
        """
        x = np.asarray(x, dtype=float)
        if x.shape != self._x.shape:
            x = check_state(x, self.nx)  # the size error, with the expected shape
        self._x[:] = x
        self._fn(*self._call_args)
        # The C function answers a non-finite state, or an overflowing co-state, with NaN in
        # every entry of u (fmin/fmax alone would turn a NaN into a bound), so one comparison
        # covers both; only then is the cause looked for.
        if self._u[0] != self._u[0]:
            if not np.isfinite(self._x).all():
                raise ValueError(
                    f"x: the state contains NaN or inf ({self._x}); the controller cannot act on a non-finite "
                    "state: check the simulation or the measurement"
                )
            raise ValueError(
                f"the exported controller returned a non-finite input at x = {self._x}: the predicted "
                "co-state is not finite there (the network overflows); the state is far outside the valid range"
            )
        return self._u.copy()

    def batch(self, X) -> np.ndarray:
        """Inputs for many states: ``X`` shape (B, nx) -> ``U`` shape (B, nu)."""
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != self.nx:
            raise ValueError(f"X: expected shape (B, {self.nx}), got shape {X.shape}")
        return np.array([self(x) for x in X]).reshape(X.shape[0], self.nu)

    def reset(self) -> None:
        """No state to forget (for :func:`~octoolbox.simulate`)."""

    def __repr__(self) -> str:
        return f"ExportedController({str(self.library)!r}, name={self.name!r}, nx={self.nx}, nu={self.nu})"
