"""Benchmark section ``datagen``: BVP solves per second, analytic CasADi Jacobians vs finite differences, 1 vs 2
worker processes, a Dask LocalCluster run (bitwise the same data).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

import octoolbox as ot

from .common import Context, perf, timed_dataset


def same_data(a, b) -> bool:
    fields = ("x0", "t", "x", "lam", "index", "status", "iterations", "cost")
    return len(a) == len(b) and all(np.array_equal(getattr(a, f), getattr(b, f)) for f in fields)


class blas_threads:
    """Set the thread count of every OpenBLAS loaded in this process (NumPy's and SciPy's), as
    threadpoolctl does, for the duration of a ``with`` block; forked worker processes inherit it.
    ``available`` is False where no OpenBLAS with a known entry point is loaded."""

    def __init__(self, n: int):
        import ctypes

        import scipy.linalg  # noqa: F401  (loads SciPy's OpenBLAS)

        self.n, self.libs = int(n), []
        try:
            maps = Path("/proc/self/maps").read_text().splitlines()
        except OSError:
            maps = []
        paths = sorted({line.split()[-1] for line in maps if "openblas" in line.lower() and ".so" in line})
        for path in paths:
            lib = ctypes.CDLL(path)
            for prefix in ("openblas", "scipy_openblas"):
                for suffix in ("", "64_"):
                    set_fn = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    get_fn = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                    if set_fn is not None and get_fn is not None:
                        set_fn.argtypes, get_fn.restype = [ctypes.c_int], ctypes.c_int
                        self.libs.append((set_fn, get_fn))
        self.available = bool(self.libs)

    def __enter__(self):
        self._old = [get_fn() for _, get_fn in self.libs]
        for set_fn, _ in self.libs:
            set_fn(self.n)
        return self

    def __exit__(self, *exc):
        for (set_fn, _), old in zip(self.libs, self._old):
            set_fn(old)
        return False



def cpu_cells(wall, cpu):
    return [f"{cpu:.1f}", f"{cpu / wall:.2f}"]


def dask_dataset(problem, x0s, workers):
    from dask.distributed import Client, LocalCluster

    start = perf()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        up = perf() - start
        dataset, wall, _ = timed_dataset(problem, x0s, executor=client.get_executor(), workers=workers)
    return dataset, wall, up


def cold_solves(problem, x0s, analytic: bool):
    """solve_bvp from the LQR guess (solve_indirect's cold stage) on solve_indirect's own
    callbacks, with its CasADi Jacobian (analytic) or without fun_jac (scipy's finite differences)."""
    from scipy.integrate import solve_bvp

    from octoolbox.solvers.canonical import CanonicalSystem
    from octoolbox.solvers.indirect import _boundary, _lqr_guess

    canonical = CanonicalSystem(problem, None)
    out = []
    start = perf()
    for x0 in x0s:
        t = problem.t_grid
        y = np.vstack(_lqr_guess(problem, x0, t))
        bc, bc_jac = _boundary(problem.pmp, np.asarray(x0, dtype=float), problem.x_target)
        with np.errstate(all="ignore"):
            sol = solve_bvp(canonical.fun, bc, t, y, fun_jac=canonical.fun_jac if analytic else None, bc_jac=bc_jac,
                            tol=1e-6, max_nodes=5000)
        out.append(sol)
    return out, perf() - start


def run(ctx: Context):
    s = ctx.s
    paper, vdp = ot.load_problem("paper_1d"), ot.load_problem("vanderpol")
    x_paper = ot.uniform_grid(-5.0, 5.0, s.paper_num)
    x_vdp = ot.box_grid([-3.0, -3.0], [3.0, 3.0], s.vdp_grid)
    rows = []
    ctx.log("datagen: paper_1d")
    d1, t1, c1 = timed_dataset(paper, x_paper, workers=1)
    d2, t2, c2 = timed_dataset(paper, x_paper, workers=2)
    ctx.log("datagen: Dask LocalCluster")
    try:
        dd, td, up = dask_dataset(paper, x_paper, 2)
        dask_row = [f"paper_1d, Dask LocalCluster (2 processes; start-up {up:.1f} s not included)", len(x_paper),
                    f"{td:.2f}", f"{len(x_paper) / td:.1f}", f"{len(dd)}/{len(x_paper)}", "", "",
                    "bitwise equal to the process pool: " + ("yes" if same_data(dd, d2) and same_data(dd, d1) else "NO")]
        dask_equal = same_data(dd, d2) and same_data(dd, d1)
    except ImportError as exc:
        dask_row, dask_equal = [f"paper_1d, Dask LocalCluster: {exc}", len(x_paper), "n/a", "", "", "", "", ""], None
    rows += [
        ["paper_1d, 1 process (serial)", len(x_paper), f"{t1:.2f}", f"{len(x_paper) / t1:.1f}", f"{len(d1)}/{len(x_paper)}",
         *cpu_cells(t1, c1), ""],
        ["paper_1d, 2 worker processes", len(x_paper), f"{t2:.2f}", f"{len(x_paper) / t2:.1f}", f"{len(d2)}/{len(x_paper)}",
         *cpu_cells(t2, c2), f"{t1 / t2:.2f}x vs 1; equal to serial: {'yes' if same_data(d1, d2) else 'NO'}"],
        dask_row,
    ]
    ctx.log(f"datagen: van der Pol, {len(x_vdp)} states, 1 then 2 processes")
    v1, tv1, cv1 = timed_dataset(vdp, x_vdp, workers=1)
    v2, tv2, cv2 = timed_dataset(vdp, x_vdp, workers=2)
    hard = v1.solve_time > 1.0
    pinned = blas_threads(1)
    if pinned.available:
        ctx.log("datagen: van der Pol again, OpenBLAS pinned to 1 thread per process")
        with pinned:
            p1, tp1, cp1 = timed_dataset(vdp, x_vdp, workers=1)
            p2, tp2, cp2 = timed_dataset(vdp, x_vdp, workers=2)
        ctx.results["datagen_pinned"] = {"speedup": tp1 / tp2, "serial_gain": tv1 / tp1, "serial_cores": cv1 / tv1,
                                         "pinned_cores": cp1 / tp1}
    rows += [
        [f"van der Pol {s.vdp_grid}x{s.vdp_grid} in [-3, 3]^2, 1 process", len(x_vdp), f"{tv1:.1f}", f"{len(x_vdp) / tv1:.1f}",
         f"{len(v1)}/{len(x_vdp)}", *cpu_cells(tv1, cv1), f"median solve {np.median(v1.solve_time):.2f} s; {int(hard.sum())} solves > 1 s "
         f"take {v1.solve_time[hard].sum():.0f} s of {v1.solve_time.sum():.0f} s"],
        [f"van der Pol {s.vdp_grid}x{s.vdp_grid}, 2 worker processes", len(x_vdp), f"{tv2:.1f}", f"{len(x_vdp) / tv2:.1f}",
         f"{len(v2)}/{len(x_vdp)}", *cpu_cells(tv2, cv2), f"{tv1 / tv2:.2f}x vs 1; equal to serial: {'yes' if same_data(v1, v2) else 'NO'}"],
    ]
    if pinned.available:
        rows += [
            [f"van der Pol {s.vdp_grid}x{s.vdp_grid}, 1 process, OpenBLAS on 1 thread", len(x_vdp), f"{tp1:.1f}",
             f"{len(x_vdp) / tp1:.1f}", f"{len(p1)}/{len(x_vdp)}", *cpu_cells(tp1, cp1),
             f"{tv1 / tp1:.2f}x vs default threads; equal: {'yes' if same_data(v1, p1) else 'NO'}"],
            [f"van der Pol {s.vdp_grid}x{s.vdp_grid}, 2 processes, OpenBLAS on 1 thread each", len(x_vdp), f"{tp2:.1f}",
             f"{len(x_vdp) / tp2:.1f}", f"{len(p2)}/{len(x_vdp)}", *cpu_cells(tp2, cp2),
             f"{tp1 / tp2:.2f}x vs 1 process; equal: {'yes' if same_data(v1, p2) else 'NO'}"],
        ]
    ctx.table("datagen", "data generation (generate_dataset, default solver options)",
              ["run", "states", "wall [s]", "solves/s", "solved", "CPU [s]", "cores used", "notes"], rows, [
                  "Each run is a full generate_dataset call (process pool start-up included, Dask cluster start-up "
                  "excluded); the arrays compared bitwise are x0, t, x, lam, index, status, iterations and cost.",
                  "CPU = user + system time of this process and its worker processes; cores used = CPU / wall. A "
                  "2-process run that uses about one core had no second core free (other processes on the "
                  "machine): its speed-up then says nothing about the code. A 1-process run that uses more than "
                  "one core does so through OpenBLAS's threads inside solve_bvp's small linear algebra; the "
                  "'OpenBLAS on 1 thread' rows repeat the runs with every OpenBLAS of the process set to one thread "
                  "(openblas_set_num_threads, inherited by the forked workers), generate_dataset unchanged.",
              ])
    ctx.results["datagen"] = {"paper_2": t2, "paper_1": t1, "vdp_speedup": tv1 / tv2, "vdp_cores": cv2 / tv2}
    # Analytic Jacobians vs finite differences, on solve_indirect's cold stage.
    rows = []
    sets = [("paper_1d", paper, x_paper)]
    step = max(1, len(x_vdp) // s.fd_states)
    sets.append(("van der Pol", vdp, x_vdp[::step][: s.fd_states]))
    for label, problem, x0s in sets:
        ctx.log(f"datagen: Jacobians, {label}")
        ana, ta = cold_solves(problem, x0s, True)
        fd, tf = cold_solves(problem, x0s, False)
        both = [(a, b) for a, b in zip(ana, fd) if a.success and b.success]
        diff = max((float(np.max(np.abs(a.sol(0.0) - b.sol(0.0)))) for a, b in both), default=float("nan"))
        for kind, sols, wall in (("analytic (CasADi)", ana, ta), ("finite differences (no fun_jac)", fd, tf)):
            ok = [x for x in sols if x.success]
            rows.append([label, kind, len(x0s), f"{wall:.2f}", f"{len(x0s) / wall:.1f}", f"{len(ok)}/{len(x0s)}",
                         f"{np.median([x.niter for x in sols]):.0f}", f"{wall / ta:.2f}x",
                         f"{diff:.1e}" if kind.startswith("finite") else ""])
    ctx.table("datagen", "BVP Jacobians: solve_indirect's CasADi Jacobian vs scipy's finite differences",
              ["problem", "fun_jac", "states", "wall [s]", "solves/s", "converged", "median iterations",
               "time / analytic", "max |y(0) analytic - FD|"], rows, [
                  "solve_bvp from the LQR guess on solve_indirect's own callbacks (its cold stage, tol 1e-6, "
                  "5000 nodes), once with fun_jac (the CasADi Jacobian) and once without it (solve_bvp's forward "
                  "differences of fun); bc_jac is given in both. van der Pol: one state in "
                  f"{step} of the grid; a state whose cold stage fails counts as not converged.",
              ])
    ctx.target("paper_1d: 101 initial states, 2 processes" if not s.quick else "paper_1d data (quick)",
               f"{t2:.2f} s", "<= 2 s", t2 <= 2.0)
    pin = ctx.results.get("datagen_pinned")
    ctx.target(f"van der Pol {len(x_vdp)} states: 1 / 2 processes", f"{tv1 / tv2:.2f}x (1 process used {cv1 / tv1:.2f} "
               f"cores, 2 used {cv2 / tv2:.2f})" + (f"; OpenBLAS on 1 thread: {pin['speedup']:.2f}x" if pin else ""),
               ">= 1.6x", tv1 / tv2 >= 1.6)
    if dask_equal is not None:
        ctx.target("Dask LocalCluster dataset bitwise equal to the process pool's", "yes" if dask_equal else "no", "yes", dask_equal)


def prose(ctx: Context) -> list[str]:
    """Where the time goes in data generation (this run's numbers)."""
    out = []
    dg, pin = ctx.results.get("datagen"), ctx.results.get("datagen_pinned")
    if dg:
        text = (f"* Data generation: paper_1d's states take {dg['paper_1'] / ctx.s.paper_num * 1e3:.0f} ms each "
                f"serially; van der Pol with 2 processes is {dg['vdp_speedup']:.2f}x as fast as with 1.")
        if pin:
            text += (f" generate_dataset runs every chunk on one BLAS thread (threadpoolctl): solve_bvp's linear "
                     f"algebra is too small to gain from BLAS threads, which would only take the other worker's "
                     f"core. The serial run keeps {pin['serial_cores']:.2f} cores busy; with every OpenBLAS also "
                     f"pinned from outside it uses {pin['pinned_cores']:.2f} cores and runs {pin['serial_gain']:.2f}x "
                     f"as fast, and 2 processes give {pin['speedup']:.2f}x.")
        out.append(text)
    return out
