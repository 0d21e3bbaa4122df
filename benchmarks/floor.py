"""Benchmark section ``floor``: primitives that bound the other figures from below: an empty Python call, a CasADi
``Function.buffer()`` call, one NumPy array operation, BLAS throughput, OSQP's own solve time.
"""

from __future__ import annotations

import numpy as np

import octoolbox as ot

from .common import Context, Settings, best_of, loop_time, pct, perf, us


def measure_floor(s: Settings) -> dict:
    """The primitives every figure is bounded by, in seconds (and flop/s)."""
    import casadi as ca

    from octoolbox.control import OSQPQP

    calls = 20_000 if not s.quick else 2_000
    f = {}

    def empty():
        pass

    f["empty_call"] = loop_time(empty, calls)
    f["perf_counter"] = loop_time(perf, calls)
    a, b, c = np.zeros(1), np.ones(1), np.zeros(1)
    f["numpy_op"] = loop_time(lambda: np.add(a, b, out=c), calls)
    x = ca.SX.sym("x")
    fun = ca.Function("twice", [x], [2 * x])
    buf, trigger = fun.buffer()
    xin, xout = np.ones(1), np.zeros(1)
    buf.set_arg(0, memoryview(xin))
    buf.set_res(0, memoryview(xout))
    f["casadi_buffer"] = loop_time(trigger, calls)
    # BLAS throughput: a GEMM big enough to reach it, and the matrix-vector product of a
    # 64-wide layer (what one controller step does), through NumPy.
    rng = np.random.default_rng(0)
    A, B = rng.standard_normal((1024, 256)), rng.standard_normal((256, 256))
    out = np.empty((1024, 256))
    best, _ = best_of(lambda: np.matmul(A, B, out=out), max(3, s.reps))
    f["gemm_flops"] = 2 * 1024 * 256 * 256 / best
    W, h, y = rng.standard_normal((64, 64)), rng.standard_normal(64), np.empty(64)
    f["matvec64"] = loop_time(lambda: np.dot(W, h, out=y), calls)
    # Transcendentals per element (the batch path's activations).
    E = np.abs(rng.standard_normal((1024, 64)))
    F = np.empty_like(E)
    f["exp_elem"] = loop_time(lambda: np.exp(E, out=F), 200) / E.size
    f["log1p_elem"] = loop_time(lambda: np.log1p(E, out=F), 200) / E.size
    # OSQP: the solver's own time on the box QP of paper_1d vs the Python call around it.
    problem = ot.load_problem("paper_1d", constrained=True)
    qp = OSQPQP(problem.R, problem.u_min, problem.u_max)
    qs = rng.uniform(-40, 40, size=(calls, 1))
    wall, own, iters = np.empty(calls), np.empty(calls), np.empty(calls)
    ext = getattr(qp, "_ext", None)
    for i, q in enumerate(qs):
        t0 = perf()
        qp.solve(q)
        wall[i] = perf() - t0
        own[i] = ext.info.run_time if ext is not None else np.nan
        iters[i] = qp.last_iter
    f["osqp_call_p50"], f["osqp_own_p50"], f["osqp_iter_p50"] = pct(wall, 50), pct(own, 50), pct(iters, 50)
    return f


def run(ctx: Context):
    f = ctx.floor()
    rows = [
        ["empty Python function call", us(f["empty_call"]), "the cost of any Python-level call"],
        ["time.perf_counter()", us(f["perf_counter"]), "one timer read (each timed step has two)"],
        ["one NumPy ufunc on a 1-element array", us(f["numpy_op"]), "NumPy's per-operation dispatch"],
        ["CasADi Function.buffer() call (x -> 2x)", us(f["casadi_buffer"]), "entering compiled CasADi code once"],
        ["NumPy 64x64 matrix-vector product", us(f["matvec64"]), f"{2 * 64 * 64 / f['matvec64'] / 1e9:.1f} GFLOP/s at that size"],
        ["BLAS GEMM 1024x256 @ 256x256", f"{f['gemm_flops'] / 1e9:.1f} GFLOP/s", "the machine's dense throughput (all BLAS threads)"],
        ["np.exp per element (1024x64 block)", f"{f['exp_elem'] * 1e9:.2f} ns", "activation cost in batches"],
        ["np.log1p per element (1024x64 block)", f"{f['log1p_elem'] * 1e9:.2f} ns", "activation cost in batches"],
        ["OSQP box QP (nu = 1): OSQPQP.solve, p50", us(f["osqp_call_p50"]),
         "Python call, in-place q update, ADMM, the exact KKT finish of its active set"],
        ["OSQP box QP (nu = 1): OSQP's own run_time, p50", us(f["osqp_own_p50"]),
         f"info.run_time: inside the C solver ({f['osqp_iter_p50']:.0f} ADMM iterations at p50, no termination checks)"],
    ]
    ctx.table("floor", "primitives that bound the figures below (microseconds unless stated)",
              ["primitive", "time", "meaning"], rows)


def prose(ctx: Context) -> list[str]:
    """Where the time goes: what the primitives of this run cost."""
    f = ctx.floor()
    return [f"* Python and the libraries: an empty call costs {us(f['empty_call'])} us, one NumPy ufunc on a "
            f"1-element array {us(f['numpy_op'])} us, one CasADi Function.buffer() call {us(f['casadi_buffer'])} us, "
            f"a NumPy 64x64 matrix-vector product {us(f['matvec64'])} us; BLAS reaches "
            f"{f['gemm_flops'] / 1e9:.0f} GFLOP/s on a large product."]
