"""octoolbox benchmark suite: the CoNN controller against the alternatives, measured side by side.

Every comparison runs in this one process on this one machine and is reported as a ratio.
Sections (``--only NAME`` runs one):

* ``floor``        -- primitives that bound the other figures from below: an empty Python
  call, a CasADi ``Function.buffer()`` call, one NumPy array operation, BLAS throughput,
  OSQP's own solve time;
* ``latency``      -- controller step latency (p50, p99 over >= 10,000 steps after warm-up),
  split into network and QP (``CoNNController.last_timing``), for every QP backend, on
  paper_1d, cartpole (4 states) and attitude (6 states, 3 inputs, non-diagonal R);
* ``alternatives`` -- paper_1d, T = 10 s, dt = 0.05 s: the expert (indirect re-solve), the
  direct NMPC (IPOPT, built once, warm started), a naive published-style baseline (torch
  eager forward plus a QP set up anew every step) and the CoNN, with closed-loop costs;
* ``batch``        -- ``CoNNController.batch`` over 10^5 states (states/s);
* ``datagen``      -- BVP solves per second, analytic CasADi Jacobians vs finite
  differences, 1 vs 2 worker processes, a Dask LocalCluster run (bitwise the same data);
* ``scaling``      -- data generation vs number of states and state dimension, controller
  latency vs network size, training time vs dataset size;
* ``training``     -- training throughput (windows/s) and the wall time to the accuracy the
  CoNN issue requires on paper_1d.

Usage::

    python benchmarks/bench.py               # the full suite (about 10-15 minutes on 2 cores)
    python benchmarks/bench.py --quick       # a smoke run of every section (the test suite runs it)
    python benchmarks/bench.py --only latency
    python benchmarks/bench.py --write       # also write BENCHMARKS.md at the repository root

Trained models and datasets are cached under ``--cache`` (default ``out/bench``); delete it
to train from scratch (the ``training`` section always trains anew, it measures that).
"""

from __future__ import annotations

import argparse
import gc
import logging
import math
import os
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np

import octoolbox as ot

REPO = Path(__file__).resolve().parent.parent
SECTIONS = ("floor", "latency", "alternatives", "batch", "datagen", "scaling", "training")
PACKAGES = ("numpy", "scipy", "casadi", "torch", "osqp", "qpsolvers", "quadprog", "clarabel", "daqp", "proxsuite",
            "dask", "distributed")
OTHER_QP = ("quadprog", "clarabel", "daqp", "proxqp")  # tried through qpsolvers when installed
perf = time.perf_counter


# ------------------------------------------------------------------------------ settings
@dataclass(frozen=True)
class Settings:
    quick: bool
    steps: int              # latency: timed steps per controller
    warmup: int             # latency: untimed steps first
    paper_num: int          # paper_1d training states (reproduce: 101)
    paper_epochs: int       # reproduce: 100
    paper_hidden: tuple     # quick mode only (a full run uses the reproduce study's)
    paper_lbfgs: int        # train_conn's default: 200
    small_num: int          # cartpole / attitude training states
    small_epochs: int
    alt_x0: int             # alternatives: closed-loop runs per controller
    alt_T: float            # alternatives: simulated seconds per run
    batch: int              # batch: states per call
    reps: int               # batch / floor: repetitions (best and median reported)
    vdp_grid: int           # datagen: van der Pol box_grid per axis
    fd_states: int          # datagen: van der Pol states in the Jacobian comparison
    counts: tuple           # scaling: numbers of initial states
    dim_count: int          # scaling: states per problem in the dimension sweep
    widths: tuple           # scaling: hidden widths (two layers each)
    train_sizes: tuple      # scaling: trajectories per training set
    scaling_epochs: int
    throughput_epochs: int
    test_num: int           # training: unseen interior states evaluated (reproduce: 20)


FULL = Settings(quick=False, steps=10_000, warmup=1_000, paper_num=101, paper_epochs=100, paper_hidden=(64, 64),
                paper_lbfgs=200, small_num=30, small_epochs=30, alt_x0=20, alt_T=10.0, batch=100_000, reps=7,
                vdp_grid=20, fd_states=40, counts=(10, 100, 1000), dim_count=20, widths=(16, 32, 64, 128, 256),
                train_sizes=(25, 50, 101), scaling_epochs=20, throughput_epochs=10, test_num=20)
QUICK = Settings(quick=True, steps=300, warmup=30, paper_num=11, paper_epochs=3, paper_hidden=(16,), paper_lbfgs=5,
                 small_num=3, small_epochs=1, alt_x0=1, alt_T=0.25, batch=2_000, reps=2, vdp_grid=2, fd_states=2,
                 counts=(3, 6), dim_count=2, widths=(16, 64), train_sizes=(5, 11), scaling_epochs=1,
                 throughput_epochs=1, test_num=2)

# Training boxes of the small latency models: near upright / near the identity attitude.
SMALL_BOX = {
    "cartpole": ([-0.5, -0.3, -0.5, -0.5], [0.5, 0.3, 0.5, 0.5]),
    "attitude": ([-0.3, -0.3, -0.3, -0.1, -0.1, -0.1], [0.3, 0.3, 0.3, 0.1, 0.1, 0.1]),
}


def exact_lam_paper(x):
    """The exact co-state of paper_1d (infinite horizon, from its HJB equation)."""
    return x * (1.0 - x + np.sqrt((1.0 - x) ** 2 + 1.0))


# ------------------------------------------------------------------------------- output
@dataclass
class Table:
    section: str
    title: str
    header: list
    rows: list
    notes: list = field(default_factory=list)

    def markdown(self) -> str:
        cells = [[str(c) for c in self.header]] + [[str(c) for c in r] for r in self.rows]
        widths = [max(len(r[i]) for r in cells) for i in range(len(self.header))]
        line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
        out = [f"### {self.section}: {self.title}", "", line(cells[0]),
               "| " + " | ".join("-" * w for w in widths) + " |"]
        out += [line(r) for r in cells[1:]]
        if self.notes:
            out.append("")
            out += [f"* {n}" for n in self.notes]
        return "\n".join(out)


@dataclass
class Target:
    what: str
    value: str
    goal: str
    passed: bool | None  # None: not measured in this run


class Context:
    def __init__(self, args, settings: Settings):
        self.args, self.s = args, settings
        self.cache = Path(args.cache) / ("quick" if settings.quick else "full")
        self.cache.mkdir(parents=True, exist_ok=True)
        self.tables: list[Table] = []
        self.targets: list[Target] = []
        self.results: dict = {}
        self._floor: dict | None = None
        self._models: dict = {}
        self._datasets: dict = {}
        self.trained_here: dict = {}

    def table(self, section, title, header, rows, notes=()):
        t = Table(section, title, header, rows, list(notes))
        self.tables.append(t)
        print("\n" + t.markdown(), flush=True)
        return t

    def target(self, what, value, goal, passed):
        self.targets.append(Target(what, value, goal, None if passed is None else bool(passed)))

    def log(self, text):
        print(f"  [{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)

    # ----------------------------------------------------------------- artifacts
    def floor(self) -> dict:
        if self._floor is None:
            self._floor = measure_floor(self.s)
        return self._floor

    def paper_dataset(self):
        return self._dataset("paper_1d", lambda: ot.uniform_grid(-5.0, 5.0, self.s.paper_num))

    def _dataset(self, name, make_x0s):
        if name in self._datasets:
            return self._datasets[name]
        problem = ot.load_problem(name)
        path = self.cache / f"{name}_dataset.npz"
        dataset = None
        if path.is_file():
            try:
                dataset = ot.CostateDataset.load(path, problem=problem)
            except (ot.DatasetError, ot.ArtifactError, ValueError) as exc:
                self.log(f"cached {path} unusable ({type(exc).__name__}); regenerating")
        if dataset is None:
            self.log(f"generating the {name} dataset")
            dataset = ot.generate_dataset(problem, make_x0s(), workers=2, progress=False)
            dataset.save(path)
        self._datasets[name] = dataset
        return dataset

    def model(self, name):
        """The CoNN of ``name`` (paper_1d: the reproduce settings; others: a small latency model)."""
        if name in self._models:
            return self._models[name]
        problem = ot.load_problem(name)
        ps = paper_settings(self.s)
        hidden = "x".join(map(str, ps["hidden"]))
        key = f"{hidden}_e{ps['epochs']}_l{ps['lbfgs']}" if name == "paper_1d" else f"{hidden}_e{self.s.small_epochs}"
        path = self.cache / f"{name}_conn_{key}.pt"  # a change of the study's settings retrains
        model = None
        if path.is_file():
            try:
                model = ot.CoNN.load(path, problem=problem)
            except (ot.ArtifactError, ot.ModelMismatchError, ValueError, KeyError) as exc:
                self.log(f"cached {path} unusable ({type(exc).__name__}); retraining")
        if model is None:
            if name == "paper_1d":
                dataset = self.paper_dataset()
                self.log("training the paper_1d CoNN (reproduce settings)")
                start = perf()
                model = train_paper(dataset, problem, self.s)
                self.trained_here[name] = perf() - start
            else:
                low, high = SMALL_BOX[name]
                dataset = self._dataset(name, lambda: ot.box_random(low, high, self.s.small_num, seed=0))
                self.log(f"training a small {name} CoNN for the latency benchmark")
                model = ot.train_conn(dataset, 11, 0.0, problem=problem, hidden=ps["hidden"],
                                      epochs=self.s.small_epochs, lbfgs_steps=0, progress=False)
            model.save(path)
        self._models[name] = model
        return model


def paper_settings(s: Settings) -> dict:
    """The training settings of ``octoolbox reproduce paper_1d`` (the plain CoNN); smaller in quick mode."""
    from octoolbox.reproduce import STUDIES

    study = STUDIES["paper_1d"]
    if s.quick:
        return {"horizon": study.horizon, "epochs": s.paper_epochs, "hidden": tuple(s.paper_hidden), "lbfgs": s.paper_lbfgs}
    return {"horizon": study.horizon, "epochs": study.epochs, "hidden": tuple(study.hidden), "lbfgs": s.paper_lbfgs}


def hidden_name(hidden) -> str:
    return "x".join(map(str, hidden))


def train_paper(dataset, problem, s: Settings):
    """train_conn with the settings of ``octoolbox reproduce paper_1d`` (plain CoNN)."""
    ps = paper_settings(s)
    return ot.train_conn(dataset, ps["horizon"], 0.0, problem=problem, epochs=ps["epochs"], hidden=ps["hidden"],
                         lbfgs_steps=ps["lbfgs"], progress=False)


# ------------------------------------------------------------------------------ helpers
def us(seconds) -> str:
    return f"{seconds * 1e6:.1f}"


def fmt_rate(rate) -> str:
    return f"{rate:,.0f}"


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values), q))


def best_of(fn, reps):
    """(best, median) wall seconds of ``reps`` calls of ``fn``."""
    times = []
    for _ in range(reps):
        start = perf()
        fn()
        times.append(perf() - start)
    return min(times), float(np.median(times))


def loop_time(fn, calls, reps=5):
    """Best per-call seconds of ``reps`` loops of ``calls`` calls."""
    best = math.inf
    for _ in range(reps):
        start = perf()
        for _ in range(calls):
            fn()
        best = min(best, (perf() - start) / calls)
    return best


def box_states(model, count, seed):
    low, high = model.x_low.numpy(), model.x_high.numpy()
    rng = np.random.default_rng(seed)
    return [np.ascontiguousarray(x) for x in rng.uniform(low, high, size=(count, model.nx))]


def step_latency(controller, states, warmup, osqp_ext=None):
    """Per-step seconds (total, network, QP) and OSQP's own run time per step (if given)."""
    for x in states[:warmup]:
        controller(x)
    timed = states[warmup:]
    n = len(timed)
    total, net, qp, own = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    split = hasattr(controller, "last_network_time")
    gc.collect()
    for i, x in enumerate(timed):
        t0 = perf()
        controller(x)
        total[i] = perf() - t0
        if split:
            net[i] = controller.last_network_time
            qp[i] = controller.last_qp_time
        if osqp_ext is not None:
            own[i] = osqp_ext.info.run_time
    if not split:
        net[:] = qp[:] = np.nan
    return total, net, qp, (own if osqp_ext is not None else None)


def network_flops(model) -> int:
    """Floating-point operations of the network up to lam_hat[0]: 2 per multiply-add."""
    sizes = [model.nx, *model.hidden, model.nx * model.nx]
    return int(2 * sum(a * b for a, b in zip(sizes[:-1], sizes[1:])))


def qp_backends():
    import qpsolvers

    return ["clip", "osqp"] + [n for n in OTHER_QP if n in qpsolvers.available_solvers]


def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    try:
        out["octoolbox"] = ot.__version__
    except AttributeError:
        pass
    return out


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (with its family and model numbers)."""
    try:
        info = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
        name = info.get("model name", platform.processor() or platform.machine())
        if "cpu family" in info and "model" in info:
            name += f" (family {info['cpu family']}, model {info['model']})"
        return name
    except OSError:
        return platform.processor() or platform.machine()


def load_average() -> str:
    try:
        return " / ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


# -------------------------------------------------------------------------------- floor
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


def section_floor(ctx: Context):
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
        ["OSQP box QP (nu = 1): OSQPQP.solve, p50", us(f["osqp_call_p50"]), "Python call, in-place q update, solve, projection"],
        ["OSQP box QP (nu = 1): OSQP's own run_time, p50", us(f["osqp_own_p50"]),
         f"info.run_time: inside the C solver ({f['osqp_iter_p50']:.0f} ADMM iterations at p50, eps 1e-10)"],
    ]
    ctx.table("floor", "primitives that bound the figures below (microseconds unless stated)",
              ["primitive", "time", "meaning"], rows)


# ------------------------------------------------------------------------------ latency
def section_latency(ctx: Context):
    s, floor = ctx.s, ctx.floor()
    rows, notes = [], []
    ctx.results["latency"] = {}
    for name in ("paper_1d", "cartpole", "attitude"):
        model = ctx.model(name)
        problem = ot.load_problem(name, constrained=True)
        states = box_states(model, s.steps + s.warmup, seed=1)
        flops = network_flops(model)
        bounds = f"|u| <= {problem.u_max[0]:g}"
        for qp in qp_backends():
            label = f"CoNN + {qp}" if qp in ("clip", "osqp") else f"CoNN + {qp} (qpsolvers)"
            try:
                controller = ot.CoNNController(model, problem, qp=qp)
            except ot.UnsupportedProblemError:
                rows.append([name, bounds, label, "n/a", "", "", "", "", "", "", "", "non-diagonal R with bounds: not the argmin"])
                continue
            ext = getattr(controller.qp, "_ext", None) if qp == "osqp" else None
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                total, net, qpt, own = step_latency(controller, states, s.warmup, ext)
            net_floor = flops / floor["gemm_flops"] + floor["casadi_buffer"]
            qp_floor = floor["casadi_buffer"] + (pct(own, 50) if own is not None else 0.0)
            step_floor = net_floor + qp_floor + floor["empty_call"]
            rows.append([name, bounds, label, us(pct(total, 50)), us(pct(total, 99)), us(pct(net, 50)), us(pct(qpt, 50)),
                         us(pct(net, 99)), us(pct(qpt, 99)), us(step_floor), f"{pct(total, 50) / step_floor:.0f}x",
                         f"OSQP run_time p50 {us(pct(own, 50))}" if own is not None else ""])
            ctx.results["latency"][(name, qp)] = {"p50": pct(total, 50), "p99": pct(total, 99), "net50": pct(net, 50),
                                                 "qp50": pct(qpt, 50), "n": len(total)}
        if name == "paper_1d":
            rows += exported_rows(ctx, model, problem, states, bounds)
    notes += [
        f"{s.steps} timed steps per row after {s.warmup} warm-up steps; states uniform in the training box of each "
        f"model (paper_1d: {hidden_name(ctx.model('paper_1d').hidden)} {ctx.model('paper_1d').activation}, trained "
        f"with the reproduce study's settings; cartpole and attitude: the same size, trained on {s.small_num} states "
        "near the target; attitude rather than oscillator_2u, since its data takes seconds).",
        "network = CoNNController.last_network_time (conn.lam0); QP = the rest of the call (state check, q, the "
        "box QP); step = perf_counter around the whole call.",
        "floor = the network's flops at the measured GEMM throughput + one CasADi buffer call for the network "
        "and one for q + one Python call (+ OSQP's own run_time, read from its info after every step, for OSQP; "
        "the qpsolvers backends' own solve times are not exposed and not in their floor); x floor = p50 / floor.",
        "The exported rows (octoolbox.export: network, q and the clip as one CasADi Function compiled to C, "
        "where a C compiler exists) show what the step costs compiled: through ctypes from Python, and in C alone.",
    ]
    ctx.table("latency", "controller step latency, microseconds",
              ["problem", "bounds", "controller", "p50 step", "p99 step", "p50 network", "p50 QP", "p99 network",
               "p99 QP", "floor", "x floor", "notes"], rows, notes)
    network_breakdown(ctx, ctx.model("paper_1d"))
    res = ctx.results["latency"]
    clip, osqp = res.get(("paper_1d", "clip")), res.get(("paper_1d", "osqp"))
    if clip:
        ctx.target("CoNN + clip step p50, paper_1d", f"{us(clip['p50'])} us", "<= 20 us", clip["p50"] <= 20e-6)
        ctx.target("CoNN + clip step p99, paper_1d", f"{us(clip['p99'])} us", "<= 60 us", clip["p99"] <= 60e-6)
    if osqp:
        ctx.target("CoNN + OSQP step p50, paper_1d", f"{us(osqp['p50'])} us", "<= 40 us", osqp["p50"] <= 40e-6)


def network_breakdown(ctx, model):
    """Where conn.lam0's time goes: the whole call, its CasADi Function alone, its parts, and
    the same Function compiled to machine code (CasADi's JIT with the system C compiler)."""
    import casadi as ca

    calls = 20_000 if not ctx.s.quick else 2_000
    x = np.array(model.x_high.numpy() * 0.3)
    rows, parts = [], {}

    def buffered(fun, n_in):
        buf, trigger = fun.buffer()
        args = [np.full(fun.size1_in(i), 0.3) for i in range(n_in)]
        outs = [np.zeros(fun.size1_out(i)) for i in range(fun.n_out())]
        for i, a in enumerate(args):
            buf.set_arg(i, memoryview(a))
        for i, o in enumerate(outs):
            buf.set_res(i, memoryview(o))
        return trigger, (buf, args, outs)

    model.lam0(x)
    parts["lam0"] = loop_time(lambda: model.lam0(x), calls)
    rows.append(["conn.lam0(x): the whole call", us(parts["lam0"]), "copy x in, one CasADi call, copy lam0 out"])
    fun = getattr(model._deployed, "function", None)
    if fun is not None:
        trigger, keep = buffered(fun, 1)
        parts["vm"] = loop_time(trigger, calls)
        rows.append(["its CasADi MX Function alone (Function.buffer())", us(parts["vm"]),
                     f"{fun.n_instructions()} virtual-machine instructions"])
        Ws = model._weights()[0]
        W = max(Ws, key=lambda w: w.size)
        h = ca.MX.sym("h", W.shape[1])
        trigger_mv, keep_mv = buffered(ca.Function("mv", [h], [ca.mtimes(ca.DM(W), h)]), 1)
        parts["matvec"], parts["matvec_size"] = loop_time(trigger_mv, calls), W.size
        rows.append([f"  its largest matrix-vector product ({W.shape[0]}x{W.shape[1]})", us(parts["matvec"]),
                     f"{W.size} multiply-adds, {parts['matvec'] / W.size * 1e9:.2f} ns each"])
        units = sum(model.hidden)
        a = ca.MX.sym("a", units)
        act = ca.if_else(a > 20.0, a, ca.log1p(ca.exp(ca.fmin(a, 20.0))))
        trigger_act, keep_act = buffered(ca.Function("act", [a], [act]), 1)
        parts["act"], parts["units"] = loop_time(trigger_act, calls), units
        rows.append([f"  its {units} softplus evaluations", us(parts["act"]), "scalar exp and log1p from libm"])
        try:
            xs = ca.MX.sym("x", model.nx)
            jit = ca.Function("conn_lam0_jit", [xs], [fun(xs)],
                              {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O3"], "verbose": False}})
            trigger_jit, keep_jit = buffered(jit, 1)
            parts["jit"] = loop_time(trigger_jit, calls)
            rows.append(["the same Function compiled (CasADi JIT, cc -O3)", us(parts["jit"]),
                         "the arithmetic itself, no interpreter"])
        except Exception as exc:  # no C compiler: say so
            rows.append(["the same Function compiled (CasADi JIT)", "n/a", f"{type(exc).__name__}: {str(exc)[:60]}"])
    ctx.table("latency", "where conn.lam0's time goes (paper_1d network, microseconds per call)",
              ["part", "time", "notes"], rows,
              ["Mean per call over loops of calls; the parts are separate CasADi Functions of the same sizes."])
    ctx.results["network_breakdown"] = parts


def exported_rows(ctx, model, problem, states, bounds):
    """The same controller exported to C (octoolbox.export), if that module and a C compiler exist."""
    try:
        from octoolbox.export import controller_function, generate_c
    except ImportError:
        return []
    try:
        gen = generate_c(controller_function(model, problem, qp="clip"), ctx.cache / "export_paper_1d_clip",
                         harness_box=(model.x_low.numpy(), model.x_high.numpy()))
        exported = gen.load()
        total, *_ = step_latency(exported, states, ctx.s.warmup)
        harness = gen.run_harness(10_000 if ctx.s.quick else 100_000)
    except Exception as exc:  # an optional comparison: report why it is missing
        return [["paper_1d", bounds, "exported C (octoolbox.export)", "n/a", "", "", "", "", "", "", "", f"{type(exc).__name__}: {exc}"[:80]]]
    ctx.results["exported"] = {"python_p50": pct(total, 50), "c_median": harness.median_ns * 1e-9}
    return [
        ["paper_1d", bounds, "exported C via ctypes (octoolbox.export)", us(pct(total, 50)), us(pct(total, 99)),
         "", "", "", "", "", "", "the whole step as one compiled C call"],
        ["paper_1d", bounds, "exported C, in the C harness (no Python)", f"{harness.median_ns / 1e3:.2f}", "",
         "", "", "", "", "", "", f"p90 {harness.p90_ns / 1e3:.2f}; one clock pair ({harness.clock_overhead_ns:.0f} ns) included"],
    ]


# ------------------------------------------------------------------------- alternatives
class NaivePublishedController:
    """The baseline of the kind published with the method: the torch model called eagerly on a
    new tensor (autograd on, all n co-states computed), q from CasADi with DM conversion, and an
    OSQP problem set up anew at every step (same tolerances as octoolbox's OSQP backend)."""

    def __init__(self, model, problem):
        import osqp
        import scipy.sparse as sp

        self.model, self.problem, self._osqp, self._sp = model, problem, osqp, sp
        self._qp_q = problem.pmp.qp_q
        self._lb, self._ub = np.array(problem.u_min), np.array(problem.u_max)
        major = int(str(getattr(osqp, "__version__", "1")).split(".")[0])
        self._settings = {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, ("polishing" if major >= 1 else "polish"): False}

    def __call__(self, x):
        import torch

        lam = self.model(torch.tensor(np.asarray(x, dtype=float).reshape(1, -1)))[0, 0].detach().numpy()
        q = np.array(self._qp_q(x, lam), dtype=float).ravel()
        nu = q.size
        solver = self._osqp.OSQP()
        solver.setup(P=self._sp.csc_matrix(np.triu(self.problem.R)), q=q, A=self._sp.identity(nu, format="csc"),
                     l=self._lb.copy(), u=self._ub.copy(), **self._settings)
        return np.clip(solver.solve().x, self._lb, self._ub)


def interior_states(dataset, count):
    """The reproduce study's unseen interior test states of paper_1d (the first ``count``)."""
    from octoolbox.reproduce import STUDIES, _test_states

    from dataclasses import replace
    study = replace(STUDIES["paper_1d"], test_num=count)
    return _test_states(study, dataset.x0)


def section_alternatives(ctx: Context):
    s = ctx.s
    problem = ot.load_problem("paper_1d")
    model = ctx.model("paper_1d")
    x0s = interior_states(ctx.paper_dataset(), s.alt_x0)
    makers = [
        ("expert: indirect re-solve, warm started", lambda: ot.ExpertController(problem)),
        ("direct NMPC: IPOPT, built once, warm started", lambda: ot.NMPCController(problem)),
        ("naive: torch eager + OSQP set up every step", lambda: NaivePublishedController(model, problem)),
        ("CoNN + OSQP", lambda: ot.CoNNController(model, problem, qp="osqp")),
        ("CoNN + clip", lambda: ot.CoNNController(model, problem, qp="clip")),
    ]
    stats = {}
    for label, make in makers:
        ctx.log(f"alternatives: {label}")
        controller = make()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ot.simulate(problem, controller, x0s[0], T=0.25)  # warm-up (imports, first builds)
            runs = [ot.simulate(problem, controller, x0, T=s.alt_T) for x0 in x0s]
        times = np.concatenate([r.controller_time for r in runs])
        stats[label] = {"p50": pct(times, 50), "p99": pct(times, 99), "J": np.array([r.cost for r in runs]),
                        "final": max(r.final_distance for r in runs), "n": times.size}
    J_ref = stats[makers[0][0]]["J"]
    clip = stats["CoNN + clip"]
    rows = []
    for label, _ in makers:
        st = stats[label]
        gaps = (st["J"] - J_ref) / J_ref
        st["median_gap"], st["max_gap"] = float(np.median(np.abs(gaps))), float(np.max(np.abs(gaps)))
        rows.append([label, us(st["p50"]), us(st["p99"]), f"{st['p50'] / clip['p50']:.0f}x",
                     f"{st['median_gap']:.2e}", f"{st['max_gap']:.2e}", f"{gaps.min():+.2e} / {gaps.max():+.2e}",
                     f"{st['final']:.1e}", st["n"]])
    ctx.table("alternatives", f"paper_1d, T = {problem.T:g} s, dt = {problem.dt:g} s: step time in the closed loop "
              "(microseconds) and cost gap vs the expert",
              ["controller", "p50 step", "p99 step", "p50 / CoNN + clip", "median |gap|", "max |gap|",
               "gap min / max", "max |x(T)|", "steps"],
              rows, [
                  f"{len(x0s)} closed-loop runs of {s.alt_T:g} s from the first unseen interior test states of the "
                  "reproduce study (x0 = " + ", ".join(f"{x[0]:.3f}" for x in x0s) + "); every controller in the same "
                  "simulate() harness, whose controller_time brackets each call.",
                  "gap = (J - J_expert) / J_expert of the closed-loop cost (ZOH, RK4); the CoNN issue's tolerance on "
                  "paper_1d: median |gap| <= 0.2 %, max <= 1 %. A negative gap is a cheaper closed loop than the "
                  "expert's: the expert holds the continuous-time optimum's u(0) over each 0.05 s sample, which is "
                  "not the best sampled input; for large negative x0 (fast, unstable dynamics) the NMPC's first input "
                  "of its discretised problem, held the same way, comes out cheaper.",
                  "NMPC: trapezoidal collocation, N = problem.N = 200 intervals over T, IPOPT warm started with the "
                  "shifted primal-dual solution. Near the target IPOPT converges in a few iterations, so most steps "
                  "of a closed loop are its cheapest case.",
              ])
    nmpc = stats["direct NMPC: IPOPT, built once, warm started"]
    naive = stats["naive: torch eager + OSQP set up every step"]
    conn_osqp = stats["CoNN + OSQP"]
    ctx.results["alternatives"] = stats
    ctx.target("NMPC p50 / CoNN + clip p50", f"{nmpc['p50'] / clip['p50']:.0f}x", ">= 200x", nmpc["p50"] / clip["p50"] >= 200)
    ctx.target("NMPC p50 / CoNN + OSQP p50", f"{nmpc['p50'] / conn_osqp['p50']:.0f}x", ">= 100x",
               nmpc["p50"] / conn_osqp["p50"] >= 100)
    ctx.target("naive p50 / CoNN + clip p50", f"{naive['p50'] / clip['p50']:.0f}x", ">= 10x", naive["p50"] / clip["p50"] >= 10)
    for label in ("CoNN + clip", "CoNN + OSQP"):
        st = stats[label]
        ctx.target(f"{label}: closed-loop cost vs expert ({len(x0s)} states)",
                   f"median |gap| {st['median_gap']:.2e}, max {st['max_gap']:.2e}", "<= 2e-3, <= 1e-2",
                   st["median_gap"] <= 2e-3 and st["max_gap"] <= 1e-2)


# -------------------------------------------------------------------------------- batch
def section_batch(ctx: Context):
    import torch

    s, floor = ctx.s, ctx.floor()
    rows = []
    for name in ("paper_1d", "cartpole"):
        model = ctx.model(name)
        problem = ot.load_problem(name, constrained=True)
        controller = ot.CoNNController(model, problem, qp="clip")
        rng = np.random.default_rng(2)
        X = rng.uniform(model.x_low.numpy(), model.x_high.numpy(), size=(s.batch, model.nx))
        U = controller.batch(X)
        check = min(1000, s.batch)
        err = float(np.max(np.abs(U[:check] - np.array([controller(x) for x in X[:check]]))))
        best, med = best_of(lambda: controller.batch(X), s.reps)
        one, _ = best_of(lambda: model.lam0_batch(X, threads=1), s.reps)
        two, _ = best_of(lambda: model.lam0_batch(X, threads=2), s.reps)
        c0, t0 = time.process_time(), perf()
        model.lam0_batch(X, threads=2)
        cores = (time.process_time() - c0) / (perf() - t0)
        loop = X[: min(s.batch, 10_000)]
        lbest, _ = best_of(lambda: [controller(x) for x in loop], 2)
        with torch.no_grad():
            Xt = torch.tensor(X)
            tbest, _ = best_of(lambda: model(Xt), s.reps)
        flops = network_flops(model) * s.batch
        act_elems = sum(model.hidden) * s.batch
        floor_s = flops / floor["gemm_flops"] + act_elems * (floor["exp_elem"] + floor["log1p_elem"])
        rows.append([name, f"{model.nx} / {'x'.join(map(str, model.hidden))}", s.batch, fmt_rate(s.batch / best),
                     fmt_rate(s.batch / med), fmt_rate(s.batch / one), f"{fmt_rate(s.batch / two)} ({cores:.1f} cores)",
                     fmt_rate(loop.shape[0] / lbest), fmt_rate(s.batch / tbest), fmt_rate(s.batch / floor_s), f"{err:.1e}"])
        ctx.results.setdefault("batch", {})[name] = {"rate": s.batch / best, "one": s.batch / one, "two": s.batch / two,
                                                     "hidden": model.hidden, "floor": s.batch / floor_s}
    ctx.table("batch", "batched controller evaluation on the clip path, states per second",
              ["problem", "nx / hidden", "states", "CoNNController.batch (best)", "(median)", "lam0_batch, 1 thread",
               "lam0_batch, 2 threads", "loop of controller(x)", "torch forward, no_grad", "floor, 1 core",
               "max |U_batch - U_loop|"], rows, [
                  f"best (and median) of {s.reps} calls on the same states, uniform in the training box. "
                  "CoNNController.batch = conn.lam0_batch (default threads) + q + the clip for all rows; the "
                  "lam0_batch columns are the network alone with 1 and 2 threads (cores = CPU time / wall of one "
                  "2-thread call: below 2 when the machine had no second core free); the loop calls the controller "
                  "once per state (10^4 states); torch computes all n co-states under no_grad, no QP.",
                  "floor, 1 core = the network's flops at the measured GEMM throughput plus one exp and one log1p "
                  "(softplus) per hidden unit at their measured per-element cost.",
              ])
    rate = ctx.results["batch"]["paper_1d"]["rate"]
    ctx.target("batched clip path, paper_1d, 10^5 states", f"{rate:,.0f} states/s", ">= 1,000,000 /s", rate >= 1e6)


# ------------------------------------------------------------------------------ datagen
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


def timed_dataset(problem, x0s, **kw):
    """(dataset, wall seconds, CPU seconds of this process and its reaped worker processes)."""
    before, start = os.times(), perf()
    dataset = ot.generate_dataset(problem, x0s, progress=False, **kw)
    wall, after = perf() - start, os.times()
    cpu = sum(getattr(after, k) - getattr(before, k) for k in ("user", "system", "children_user", "children_system"))
    return dataset, wall, cpu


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

    from octoolbox.solvers.indirect import _boundary, _Canonical, _lqr_guess

    canonical = _Canonical(problem, None)
    out = []
    start = perf()
    for x0 in x0s:
        t = problem.t_grid
        y = np.vstack(_lqr_guess(problem, x0, t))
        bc, bc_jac = _boundary(problem.nx, np.asarray(x0, dtype=float), problem.x_target)
        with np.errstate(all="ignore"):
            sol = solve_bvp(canonical.fun, bc, t, y, fun_jac=canonical.fun_jac if analytic else None, bc_jac=bc_jac,
                            tol=1e-6, max_nodes=5000)
        out.append(sol)
    return out, perf() - start


def section_datagen(ctx: Context):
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


# ------------------------------------------------------------------------------ scaling
def random_conn(problem, hidden, seed=0):
    """A CoNN of the given size with random weights (latency does not depend on the values)."""
    import scipy.linalg
    import torch

    gain = ot.lqr(problem)
    step = scipy.linalg.expm(gain.A_cl * problem.dt)
    P = [gain.P]
    for _ in range(10):
        P.append(P[-1] @ step)
    torch.manual_seed(seed)
    model = ot.CoNN(problem.nx, 11, dt=problem.dt, x_target=problem.x_target, P_lqr=np.array(P),
                    x_mean=np.zeros(problem.nx), x_std=np.full(problem.nx, 3.0), out_scale=1.0, hidden=hidden,
                    x_low=np.full(problem.nx, -5.0), x_high=np.full(problem.nx, 5.0),
                    problem_name=problem.name, fingerprint=problem.fingerprint)
    return model.eval()


def section_scaling(ctx: Context):
    import octoolbox.network.conn as conn_module

    s, floor = ctx.s, ctx.floor()
    paper = ot.load_problem("paper_1d")
    # data generation vs number of states
    rows = []
    for count in s.counts:
        ctx.log(f"scaling: paper_1d, {count} states")
        d, wall, _ = timed_dataset(paper, ot.uniform_grid(-5.0, 5.0, count), workers=2)
        rows.append([count, f"{wall:.2f}", f"{count / wall:.1f}", f"{1e3 * wall / count:.1f}",
                     f"{1e3 * np.median(d.solve_time):.1f}", f"{len(d)}/{count}"])
    ctx.table("scaling", "data generation time vs number of initial states (paper_1d, 2 worker processes)",
              ["states", "wall [s]", "solves/s", "wall per state [ms]", "median solve [ms]", "solved"], rows,
              ["uniform_grid(-5, 5, states); the fixed cost (pool start-up, problem rebuilt per worker) shows at "
               "small counts."])
    # data generation vs state dimension
    rows = []
    dims = [
        ("paper_1d", lambda n: ot.uniform_grid(-5.0, 5.0, n), "uniform in [-5, 5]"),
        ("vanderpol", lambda n: ot.box_random([-3.0, -3.0], [3.0, 3.0], n, seed=0), "random in [-3, 3]^2"),
        ("cartpole", lambda n: ot.box_random(*SMALL_BOX["cartpole"], n, seed=0), "random, |theta| <= 0.3"),
        ("attitude", lambda n: ot.box_random(*SMALL_BOX["attitude"], n, seed=0), "random, |sigma_i| <= 0.3, |omega_i| <= 0.1"),
    ]
    for name, make, where in dims:
        ctx.log(f"scaling: {name}, {s.dim_count} states")
        problem = ot.load_problem(name)
        d, wall, _ = timed_dataset(problem, make(s.dim_count), workers=2)
        rows.append([name, problem.nx, problem.nu, problem.N + 1, where, f"{wall:.2f}", f"{s.dim_count / wall:.1f}",
                     f"{np.median(d.solve_time):.3f}", f"{len(d)}/{s.dim_count}"])
    ctx.table("scaling", f"data generation time vs state dimension ({s.dim_count} initial states, 2 worker processes)",
              ["problem", "nx", "nu", "grid points", "states", "wall [s]", "solves/s", "median solve [s]", "solved"], rows,
              ["attitude, the largest shipped problem, has T = 30 s (601 grid points) where the others have 10 s."])
    # controller latency vs network size
    rows = []
    problem = ot.load_problem("paper_1d", constrained=True)
    states = box_states(random_conn(paper, (16,)), s.steps + s.warmup, seed=3)
    x1 = np.array([1.0])
    saved = conn_module.CASADI_MAX_WEIGHTS
    try:
        for width in s.widths:
            model = random_conn(paper, (width, width))
            flops = network_flops(model)
            paths = {}
            for path, limit in (("casadi", math.inf), ("numpy", -1)):
                conn_module.CASADI_MAX_WEIGHTS = limit
                model._deployed = None
                model.lam0(x1)
                paths[path] = loop_time(lambda: model.lam0(x1), 2_000 if not s.quick else 200)
            conn_module.CASADI_MAX_WEIGHTS = saved
            model._deployed = None
            controller = ot.CoNNController(model, problem, qp="clip")
            used = "casadi" if model._deployed.function is not None else "numpy"
            total, net, _, _ = step_latency(controller, states, s.warmup)
            Ws = model._weights()[0]
            bufs = [np.empty(W.shape[0]) for W in Ws]
            z = np.ones(model.nx)

            def matvecs():
                h = z
                for W, b in zip(Ws, bufs):
                    h = np.dot(W, h, out=b)

            chain = loop_time(matvecs, 2_000 if not s.quick else 200)
            rows.append([f"{width}x{width}", sum(W.size for W in Ws), flops, used,
                         us(paths["casadi"]), us(paths["numpy"]), us(pct(net, 50)), us(pct(total, 50)), us(pct(total, 99)),
                         f"{flops / floor['gemm_flops'] * 1e9:.0f} ns", us(chain)])
    finally:
        conn_module.CASADI_MAX_WEIGHTS = saved
    ctx.table("scaling", "controller latency vs network size (paper_1d, |u| <= 20.1, clip; microseconds)",
              ["hidden", "weights", "flops", "lam0 path", "lam0 CasADi", "lam0 NumPy", "p50 network", "p50 step",
               "p99 step", "flops at GEMM rate", "bare NumPy matvecs"], rows, [
                  "Random weights (the cost does not depend on them). lam0 CasADi / NumPy: mean per call of each "
                  "deployment path forced; lam0 path: the one CoNN.lam0 picks (CasADi up to "
                  f"{saved} weights). bare NumPy matvecs: the network's three matrix-vector products alone, no activations.",
              ])
    # training time vs dataset size
    rows = []
    dataset = ctx.paper_dataset()
    for size in s.train_sizes:
        idx = np.unique(np.round(np.linspace(0, len(dataset) - 1, size)).astype(int))
        sub = dataset.subset(idx)
        ctx.log(f"scaling: training on {len(sub)} trajectories")
        start = perf()
        model = ot.train_conn(sub, 11, 0.0, problem=paper, epochs=s.scaling_epochs, hidden=paper_settings(s)["hidden"],
                              lbfgs_steps=0, patience=10**9, progress=False)
        wall = perf() - start
        windows = model.meta["training"]["windows_train"]
        rows.append([len(sub), windows, s.scaling_epochs, f"{wall:.2f}", f"{wall / s.scaling_epochs:.3f}",
                     fmt_rate(windows * s.scaling_epochs / wall)])
    ctx.table("scaling", f"training time vs dataset size (paper_1d, {hidden_name(paper_settings(s)['hidden'])}, Adam "
              "only, fixed epochs)",
              ["trajectories", "training windows", "epochs", "wall [s]", "s / epoch", "windows/s"], rows,
              ["train_conn(horizon 11, continuity 0, batch 256, lbfgs_steps=0); wall includes the per-epoch "
               "validation pass."])


# ----------------------------------------------------------------------------- training
def closed_loop_gaps(model, problem, x0s):
    """Closed-loop gap of the CoNN vs the ZOH closed loop of the exact law (what the expert computes)."""
    conn = ot.CoNNController(model, problem, qp="clip")
    exact = ot.CoNNController(exact_lam_paper, problem, qp="clip")
    gaps = []
    for x0 in x0s:
        J = ot.simulate(problem, conn, x0).cost
        J_ref = ot.simulate(problem, exact, x0).cost
        gaps.append((J - J_ref) / J_ref)
    return np.array(gaps)


def section_training(ctx: Context):
    s = ctx.s
    paper = ot.load_problem("paper_1d")
    dataset = ctx.paper_dataset()
    hidden = paper_settings(s)["hidden"]
    rows = []
    for weight, threads in ((0.0, 1), (0.0, 2), (1.0, 1), (1.0, 2)):
        ctx.log(f"training: throughput, continuity {weight:g}, {threads} torch thread(s)")
        start = perf()
        model = ot.train_conn(dataset, 11, weight, problem=paper, epochs=s.throughput_epochs, hidden=hidden,
                              lbfgs_steps=0, patience=10**9, num_threads=threads, progress=False)
        wall = perf() - start
        windows = model.meta["training"]["windows_train"]
        rows.append(["prediction" if weight == 0 else "prediction + continuity", threads, windows, s.throughput_epochs,
                     f"{wall:.2f}", fmt_rate(windows * s.throughput_epochs / wall)])
    ctx.table("training", f"training throughput (paper_1d, {len(dataset)} trajectories, {hidden_name(hidden)}, Adam, "
              "batch 256)",
              ["loss", "torch threads", "windows", "epochs", "wall [s]", "windows/s"], rows,
              ["windows/s = training windows x epochs / wall (the per-epoch validation pass included). train_conn "
               "uses 1 torch thread by default; a second intra-op thread only pays when a core is free, which the "
               "load average at the top of this report tells."])
    # wall time to the required accuracy
    if "paper_1d" in ctx.trained_here:
        wall = ctx.trained_here["paper_1d"]
        model = ctx.model("paper_1d")
    else:
        ctx.log("training: paper_1d with the reproduce settings")
        start = perf()
        model = train_paper(dataset, paper, s)
        wall = perf() - start
        model.save(ctx.cache / "paper_1d_conn.pt")
        ctx._models["paper_1d"] = model
    x0s = interior_states(dataset, s.test_num)
    gaps = closed_loop_gaps(model, paper, x0s)
    med, mx = float(np.median(np.abs(gaps))), float(np.max(np.abs(gaps)))
    data_wall = ctx.results.get("datagen", {}).get("paper_2")
    ok = med <= 2e-3 and mx <= 1e-2
    ctx.table("training", "wall time to the accuracy the CoNN issue requires (paper_1d)",
              ["training", "epochs", "L-BFGS steps", "wall [s]", "data generation [s]", "median |gap|", "max |gap|",
               "accuracy reached"],
              [[f"reproduce settings ({hidden_name(hidden)} {model.activation}, horizon {model.n}, no continuity)"
                if not s.quick else "quick settings",
                model.meta["training"]["epochs"], model.meta["training"]["lbfgs_steps"], f"{wall:.1f}",
                f"{data_wall:.2f}" if data_wall is not None else "(datagen not run)", f"{med:.2e}", f"{mx:.2e}",
                "yes" if ok else "no"]],
              [f"gap = (J_CoNN - J_exact) / J_exact over {len(x0s)} unseen interior states of the reproduce study, "
               "both closed loops with the same ZOH and RK4, J_exact from the exact law lam(x) = x (1 - x + "
               "sqrt((1 - x)^2 + 1)) through the same controller (what the expert computes for paper_1d); "
               "required: median |gap| <= 0.2 %, max <= 1 %.",
               "train_conn runs torch on 1 thread (its default); the wall time includes the per-epoch validation "
               "and the L-BFGS polish."])
    ctx.results["training"] = {"wall": wall, "median": med, "max": mx}
    ctx.target("paper_1d training to the required accuracy", f"{wall:.1f} s (median |gap| {med:.1e}, max {mx:.1e})",
               "<= 60 s with median <= 2e-3, max <= 1e-2", wall <= 60 and ok)


# -------------------------------------------------------------------------------- report
def targets_table(ctx: Context) -> Table:
    tag = " (quick sizes)" if ctx.s.quick else ""
    rows = [[t.what, t.value, t.goal, ("pass" if t.passed else "MISS") + tag] for t in ctx.targets]
    return Table("targets", "every target of the performance issue, measured in this run",
                 ["target", "measured", "goal", "result"], rows)


def floor_prose(ctx: Context) -> list[str]:
    """Where the time goes, from the numbers of this run."""
    if ctx._floor is None:
        return []
    f, out = ctx._floor, []
    lat = ctx.results.get("latency", {})
    clip, osqp = lat.get(("paper_1d", "clip")), lat.get(("paper_1d", "osqp"))
    model = ctx._models.get("paper_1d")
    out.append(f"* Python and the libraries: an empty call costs {us(f['empty_call'])} us, one NumPy ufunc on a "
               f"1-element array {us(f['numpy_op'])} us, one CasADi Function.buffer() call {us(f['casadi_buffer'])} us, "
               f"a NumPy 64x64 matrix-vector product {us(f['matvec64'])} us; BLAS reaches "
               f"{f['gemm_flops'] / 1e9:.0f} GFLOP/s on a large product.")
    if clip and model is not None:
        flops = network_flops(model)
        exported = ctx.results.get("exported")
        parts = ctx.results.get("network_breakdown", {})
        text = (f"* CoNN + clip on paper_1d: p50 {us(clip['p50'])} us = network {us(clip['net50'])} us + the rest "
                f"{us(clip['qp50'])} us (state check, q and the clip in one CasADi call, copies). The network's "
                f"{flops} flops would take {flops / f['gemm_flops'] * 1e9:.0f} ns at the BLAS rate, but one state "
                "is a chain of matrix-vector products and scalar transcendentals that no BLAS speeds up.")
        if "vm" in parts:
            text += (f" Of conn.lam0's {us(parts['lam0'])} us, the CasADi Function takes {us(parts['vm'])} us: its "
                     f"largest matrix-vector product {us(parts['matvec'])} us ({parts['matvec'] / parts['matvec_size'] * 1e9:.2f} "
                     f"ns per multiply-add) and its {parts['units']} softplus evaluations {us(parts['act'])} us; the "
                     "rest is the Python call and the copies.")
        if "jit" in parts:
            text += (f" Compiled to machine code (CasADi's JIT, cc -O3) the same Function takes {us(parts['jit'])} us, "
                     f"so CasADi's interpreter adds {parts['vm'] / parts['jit'] - 1:.0%} to the arithmetic.")
        if exported:
            ratio = clip["p50"] / exported["python_p50"]
            text += (f" The whole step generated as C by octoolbox.export takes {exported['c_median'] * 1e6:.2f} us in C "
                     f"(its network unrolled to scalar code) and {us(exported['python_p50'])} us called from Python "
                     "through ctypes; " + (f"the CoNNController step is {ratio:.1f}x that." if ratio >= 1 else
                                            f"the CoNNController step is faster than that ({ratio:.1f}x): from Python, "
                                            "ctypes' per-call cost outweighs what the compiled code saves."))
        out.append(text)
    if osqp:
        binding = f["osqp_call_p50"] - f["osqp_own_p50"]
        out.append(f"* CoNN + OSQP on paper_1d: p50 {us(osqp['p50'])} us, of which the QP side {us(osqp['qp50'])} us. "
                   f"OSQP's own run_time is {us(f['osqp_own_p50'])} us per solve ({f['osqp_iter_p50']:.0f} ADMM "
                   f"iterations at eps 1e-10, an exact answer on a 1-variable box QP that the clip solves in one "
                   f"operation), and OSQPQP.solve takes {us(f['osqp_call_p50'])} us around it: the other "
                   f"{us(binding)} us are OSQP's Python bindings (update_data_vec, solve, reading info and the "
                   "solution) and the projection into the box.")
    b = ctx.results.get("batch", {}).get("paper_1d")
    if b:
        units = sum(b["hidden"])
        out.append(f"* Batched (paper_1d): {b['rate']:,.0f} states/s; the network alone {b['one']:,.0f}/s on one "
                   f"thread and {b['two']:,.0f}/s on two. Per state it needs {units} softplus evaluations (exp + log1p "
                   f"at {(f['exp_elem'] + f['log1p_elem']) * 1e9:.1f} ns per element) besides the matrix products; "
                   f"the one-core floor of both together is {b['floor']:,.0f} states/s.")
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
    alt = ctx.results.get("alternatives")
    if alt:
        nmpc = alt["direct NMPC: IPOPT, built once, warm started"]
        exp = alt["expert: indirect re-solve, warm started"]
        naive = alt["naive: torch eager + OSQP set up every step"]
        out.append(f"* The alternatives are bounded by their solvers: a warm-started IPOPT solve of the 200-interval "
                   f"collocation NLP takes {nmpc['p50'] * 1e3:.2f} ms at p50, a warm-started solve_bvp of the TPBVP "
                   f"{exp['p50'] * 1e3:.2f} ms. The naive baseline's {us(naive['p50'])} us go to torch's eager "
                   "dispatch (a new tensor, autograd on, every co-state computed) and to OSQP's setup (matrix "
                   "checks, KKT factorisation) repeated at every step.")
    tr = ctx.results.get("training")
    if tr:
        hidden = "x".join(map(str, model.hidden)) if model is not None else "the"
        out.append(f"* Training to the required accuracy took {tr['wall']:.0f} s on one torch thread (train_conn's "
                   "default): Adam epochs plus the L-BFGS polish, each step a forward and backward pass through the "
                   f"{hidden} network on a mini-batch of 256 windows, small enough that torch's per-operation dispatch "
                   "weighs as much as the arithmetic (windows/s in the training tables, with 1 and 2 threads).")
    return out


def write_markdown(ctx: Context, path: Path, started: str, load_start: str, load_end: str, wall: float):
    v = versions()
    lines = [
        "# Benchmarks",
        "",
        f"Written by `python benchmarks/bench.py{' --quick' if ctx.s.quick else ''}"
        f"{' --only ' + ctx.args.only if ctx.args.only else ''} --write` on {started} "
        f"({wall / 60:.1f} min).{' QUICK RUN: smoke-test sizes, not the real figures.' if ctx.s.quick else ''}",
        "",
        f"* Machine: {cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}",
        f"* Load average (1 / 5 / 15 min) at start {load_start}, at the end {load_end}: on a shared machine other "
        "processes take CPU time, which shows most in the p99 columns.",
        "* Versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
        "",
        "Every comparison below was measured in this one run, in one process, on this machine. Times are wall-clock "
        "(`time.perf_counter`).",
        "",
        "## Targets",
        "",
        targets_table(ctx).markdown().split("\n", 2)[2],
        "",
        "## Where the time goes",
        "",
        *floor_prose(ctx),
        "",
        "## Tables",
        "",
    ]
    for t in ctx.tables:
        lines += [t.markdown(), ""]
    path.write_text("\n".join(lines))


RUNNERS = {
    "floor": section_floor,
    "latency": section_latency,
    "alternatives": section_alternatives,
    "batch": section_batch,
    "datagen": section_datagen,
    "scaling": section_scaling,
    "training": section_training,
}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smoke-test sizes: every section in seconds")
    parser.add_argument("--only", choices=SECTIONS, help="run one section")
    parser.add_argument("--write", action="store_true", help="write the report (BENCHMARKS.md at the repository root)")
    parser.add_argument("--output", default=str(REPO / "BENCHMARKS.md"), help="where --write writes (default: %(default)s)")
    parser.add_argument("--cache", default="out/bench", help="folder for cached datasets and models (default: %(default)s)")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else FULL
    ctx = Context(args, settings)
    started = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load_start = load_average()
    print(f"octoolbox benchmarks{' (quick)' if args.quick else ''}: {cpu_model()}, {os.cpu_count()} cores, "
          f"load average {load_start}, {started}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions().items()))
    start = perf()
    logging.getLogger("distributed").setLevel(logging.ERROR)
    for name in ([args.only] if args.only else SECTIONS):
        ctx.log(f"section {name}")
        RUNNERS[name](ctx)
    wall = perf() - start
    print("\n" + targets_table(ctx).markdown())
    lines = floor_prose(ctx)
    if lines:
        print("\n### where the time goes\n\n" + "\n".join(lines))
    load_end = load_average()
    print(f"\nwall {wall / 60:.1f} min; load average at the end {load_end}")
    if args.write:
        write_markdown(ctx, Path(args.output), started, load_start, load_end, wall)
        print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
