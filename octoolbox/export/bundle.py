"""One call that writes an exported controller into a folder, with a README saying how to
call it (what ``octoolbox export`` does)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..control.controller import check_model_problem
from ..io import atomic_path, atomic_write_text
from .casadi_export import _resolve_qp, controller_function

__all__ = ["TARGETS", "export_controller"]

#: Export targets of :func:`export_controller` (and of ``octoolbox export --to``).
TARGETS = ("c", "onnx", "casadi")

_NAME = "conn_controller"


def _vec(values) -> str:
    return np.array2string(np.asarray(values, dtype=float), precision=17, separator=", ")


def _header(conn, problem, source, qp: str | None) -> str:
    lines = [
        f"# Exported CoNN controller for problem `{problem.name}`",
        "",
        "Written by `octoolbox export`" + (f" from the model `{source}`" if source else "") + ".",
        "",
        f"- state x: nx = {problem.nx}; input u: nu = {problem.nu}; target x_t = {_vec(problem.x_target)}, "
        f"u_t = {_vec(problem.u_target)}",
        f"- input bounds: u_min = {_vec(problem.u_min)}, u_max = {_vec(problem.u_max)}",
        f"- input weight R = {np.array2string(np.asarray(problem.R), precision=17, separator=', ')}",
        f"- network: {conn.n} predicted co-states, hidden layers {list(conn.hidden)}, {conn.activation}, "
        f"extrapolation `{conn.extrapolation}` (training box {_vec(conn.x_low.numpy())} .. {_vec(conn.x_high.numpy())})",
        f"- problem fingerprint: {problem.fingerprint}",
    ]
    if qp is not None:
        method = {
            "clip": "the per-input clip of -R^-1 q (exact: R is diagonal or no bound is finite)",
            "enumerate": "exact active-set enumeration (every free/lower/upper pattern of the inputs, "
                         "the reduced linear system solved in closed form, the KKT point selected)",
        }[qp]
        lines += [
            "",
            "u(x) is the whole controller: the co-state lam0 = lam_hat[0](x) from the network, "
            "q = g(x)' lam0 - R u_t, and the argmin of 1/2 u'R u + q'u over u_min <= u <= u_max by "
            f"{method}. The result always lies inside the bounds.",
            "",
            "**Non-finite states.** If x contains NaN or inf (or the network overflows at x), every entry "
            "of u is NaN: the function never answers such a state with a finite input. Check for it, "
            "or use the Python wrapper, which raises ValueError.",
        ]
    return "\n".join(lines) + "\n"


def _casadi(conn, problem, out: Path, qp: str, source) -> list[Path]:
    fun = controller_function(conn, problem, qp=qp, name=_NAME)
    path = out / "controller.casadi"
    with atomic_path(path) as tmp:
        fun.save(tmp)
    readme = _header(conn, problem, source, _resolve_qp(qp, problem)) + f"""
## controller.casadi

A serialised CasADi Function `{_NAME}:(x[{problem.nx}])->(u[{problem.nu}])`; CasADi alone loads it:

```python
import casadi
import numpy as np

controller = casadi.Function.load("controller.casadi")
u = controller(np.zeros(({problem.nx}, 1)))          # DM of shape ({problem.nu}, 1)
U = controller(np.zeros(({problem.nx}, 100)))        # 100 states as columns -> ({problem.nu}, 100)
```

It is an SX Function: embed it in an MX graph (`controller(x_mx)`), map it
(`controller.map(N)`), or generate C from it (`controller.generate("c.c", {{"with_header": True}})`).
"""
    return [path, atomic_write_text(out / "README.md", readme)]


def _c(conn, problem, out: Path, qp: str, source) -> list[Path]:
    from .codegen import generate_c

    fun = controller_function(conn, problem, qp=qp, name=_NAME)
    low, high = conn.x_low.numpy(), conn.x_high.numpy()
    box = (low, high) if np.isfinite(low).all() and np.isfinite(high).all() else None
    gen = generate_c(fun, out, harness_box=box)
    nx, nu = problem.nx, problem.nu
    readme = _header(conn, problem, source, _resolve_qp(qp, problem)) + f"""
## Files

- `{gen.source.name}`, `{gen.header.name}`: the controller as C code (CasADi's code generator;
  `casadi_real` is `double`, `casadi_int` is `long long int`); no dependency but `libm`.
- `{gen.library.name}`: the same, compiled (`cc -O3 -shared -fPIC {gen.source.name} -o {gen.library.name} -lm`).
- `main.c`, `harness`: a latency harness (`cc -O3 main.c {gen.source.name} -o harness -lm`).

## From C

```c
#include "{gen.header.name}"

casadi_int sz_arg, sz_res, sz_iw, sz_w;
{_NAME}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);   /* once: work sizes */
/* allocate arg[sz_arg], res[sz_res], iw[sz_iw], w[sz_w] once */
double x[{nx}], u[{nu}];
arg[0] = x; res[0] = u;
{_NAME}(arg, res, iw, w, 0);                     /* u = controller(x); returns 0 */
```

The call allocates nothing and keeps no state; threads need their own `iw` and `w`.

## From Python

```python
from octoolbox.export import ExportedController

controller = ExportedController("{gen.library.name}")
u = controller(x)                     # x: shape ({nx},) -> u: shape ({nu},); ValueError on NaN/inf
```

or without octoolbox, `casadi.external("{_NAME}", "./{gen.library.name}")` gives a CasADi Function.

## Latency

```bash
./harness 100000        # median / p90 of individually timed calls, tight-loop mean, clock cost (ns)
./harness --eval {' '.join(['0.5'] * nx)}  # u at one state, one entry per line
```
"""
    return [gen.source, gen.header, gen.library, gen.harness_source, gen.harness,
            atomic_write_text(out / "README.md", readme)]


def _onnx(conn, problem, out: Path, source) -> list[Path]:
    from .onnx_export import export_onnx

    nx, n = conn.nx, conn.n
    full = export_onnx(conn, out / "lam_hat.onnx")
    first = export_onnx(conn, out / "lam0.onnx", first_only=True)
    readme = _header(conn, problem, source, None) + f"""
## Files

- `lam_hat.onnx`: input `x` (float64, shape (B, {nx})) -> output `lam` (float64, shape (B, {n}, {nx})),
  all {n} predicted co-states lam_hat[0..{n - 1}] on the grid dt = {conn.dt:g} s.
- `lam0.onnx`: input `x` (float64, shape (B, {nx})) -> output `lam0` (float64, shape (B, {nx})), the
  first co-state, the one the controller needs.

B is free. The metadata (`metadata_props`) records the problem name and fingerprint.

```python
import numpy as np
import onnxruntime as ort

session = ort.InferenceSession("lam0.onnx", providers=["CPUExecutionProvider"])
lam0 = session.run(["lam0"], {{"x": np.zeros((1, {nx}))}})[0]      # shape (1, {nx})
```

## From the co-state to the input

The network gives the co-state only. The controller's input is the argmin of
`1/2 u'R u + q'u` over `u_min <= u <= u_max` with `q = g(x)' lam0 - R u_t` (R, u_t and the
bounds above). For the whole controller in one piece use `octoolbox export ... --to c` or
`--to casadi`.
"""
    return [full, first, atomic_write_text(out / "README.md", readme)]


def export_controller(conn, problem, to: str, out_dir, *, qp: str = "auto", source: str | None = None) -> list[Path]:
    """Write the exported controller of ``conn`` for ``problem`` into ``out_dir``, with a README.

    Parameters
    ----------
    conn : CoNN
    problem : ControlAffineProblem
        With the input bounds to enforce.
    to : str
        ``"casadi"`` (``controller.casadi``, a serialised CasADi Function ``x -> u``),
        ``"c"`` (C source and header, shared library, harness; see :func:`generate_c`) or
        ``"onnx"`` (``lam_hat.onnx`` and ``lam0.onnx``, the network only).
    out_dir : str or Path
        Created if missing; files of the same names are overwritten.
    qp : str
        Box-QP method of the ``"casadi"`` and ``"c"`` targets (see :func:`controller_function`).
    source : str, optional
        Where the model came from, quoted in the README.

    Returns
    -------
    list of Path
        The files written, README.md last.

    Raises
    ------
    ValueError
        An unknown ``to`` or ``qp``, a model for another problem, or ``out_dir`` is a file.
    UnsupportedProblemError
        The QP method does not apply to the problem (see :func:`controller_function`).
    RuntimeError
        ``"c"``: no C compiler, or compiling failed.
    ImportError
        ``"onnx"``: the ``onnx`` extra is not installed.
    """
    if to not in TARGETS:
        raise ValueError(f"to: expected one of {list(TARGETS)}, got {to!r}")
    check_model_problem(conn, problem)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir: {str(out)!r} is a file, expected a folder; give a new or existing folder")
    out.mkdir(parents=True, exist_ok=True)
    if to == "casadi":
        return _casadi(conn, problem, out, qp, source)
    if to == "c":
        return _c(conn, problem, out, qp, source)
    return _onnx(conn, problem, out, source)
