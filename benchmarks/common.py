"""What every benchmark section shares: the run's settings, the Context that collects tables,
targets and results and caches datasets and models, the timing helpers, the machine's
description, and the one door to the reproduce study's settings (:func:`study`)."""

from __future__ import annotations

import gc
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path

import numpy as np

import octoolbox as ot

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("numpy", "scipy", "casadi", "torch", "osqp", "qpsolvers", "quadprog", "clarabel", "daqp", "proxsuite",
            "dask", "distributed")
OTHER_QP = ("quadprog", "clarabel", "daqp", "proxqp")  # tried through qpsolvers when installed
perf = time.perf_counter
#: main before the training rework (issue 10) and the global constrained solves (issue 12): the reference of the
#: sections that compare against main (training throughput, constrained solve time).
MAIN_COMMIT = "ca8f56c"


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
    edge_states: int        # solvers: van der Pol edge states drawn (the state (3, -2.3807) comes on top)
    peer_states: int        # solvers: satellite states of the published optima (the file holds 8)
    quat_states: int        # solvers: quaternion attitude states
    pin_limit: float        # solvers: time_limit of the solves on the quaternion problem with q0 pinned
    solve_reps: int         # solvers: timed solves per state and solver (the best counts)


FULL = Settings(quick=False, steps=10_000, warmup=1_000, paper_num=101, paper_epochs=100, paper_hidden=(64, 64),
                paper_lbfgs=200, small_num=30, small_epochs=30, alt_x0=20, alt_T=10.0, batch=100_000, reps=7,
                vdp_grid=20, fd_states=40, counts=(10, 100, 1000), dim_count=20, widths=(16, 32, 64, 128, 256),
                train_sizes=(25, 50, 101), scaling_epochs=20, throughput_epochs=10, test_num=20, edge_states=60,
                peer_states=8, quat_states=5, pin_limit=10.0, solve_reps=3)
QUICK = Settings(quick=True, steps=300, warmup=30, paper_num=11, paper_epochs=3, paper_hidden=(16,), paper_lbfgs=5,
                 small_num=3, small_epochs=1, alt_x0=1, alt_T=0.25, batch=2_000, reps=2, vdp_grid=2, fd_states=2,
                 counts=(3, 6), dim_count=2, widths=(16, 64), train_sizes=(5, 11), scaling_epochs=1,
                 throughput_epochs=1, test_num=2, edge_states=3, peer_states=2, quat_states=2, pin_limit=2.0,
                 solve_reps=1)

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
        self.floor_values: dict | None = None  # the floor section's primitives
        self.models: dict = {}
        self.datasets: dict = {}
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
        """The floor section's primitives, measured once on first use (other sections divide by them)."""
        if self.floor_values is None:
            from .floor import measure_floor

            self.floor_values = measure_floor(self.s)
        return self.floor_values

    def paper_dataset(self):
        return self._dataset("paper_1d", lambda: ot.uniform_grid(-5.0, 5.0, self.s.paper_num))

    def _dataset(self, name, make_x0s):
        if name in self.datasets:
            return self.datasets[name]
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
        self.datasets[name] = dataset
        return dataset

    def model(self, name):
        """The CoNN of ``name`` (paper_1d: the reproduce settings; others: a small latency model)."""
        if name in self.models:
            return self.models[name]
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
                model = ot.train_conn(dataset, horizon=11, continuity_weight=0.0, problem=problem, hidden=ps["hidden"],
                                      epochs=self.s.small_epochs, lbfgs_steps=0, progress=False)
            model.save(path)
        self.models[name] = model
        return model


def study(name: str):
    """The reproduce study ``name``: (its :class:`octoolbox.Study`, ``test_states(count, train_x0)`` -> its
    first ``count`` unseen test states). The one place the benchmarks read octoolbox's study definitions."""
    settings = ot.load_study(name)
    return settings, lambda count, train_x0: replace(settings.tests, count=count).states(settings.training, train_x0)


def paper_settings(s: Settings) -> dict:
    """The training settings of ``octoolbox reproduce paper_1d`` (the plain CoNN); smaller in quick mode."""
    settings, _ = study("paper_1d")
    net = settings.network
    if s.quick:
        return {"horizon": net.horizon, "epochs": s.paper_epochs, "hidden": tuple(s.paper_hidden),
                "lbfgs": s.paper_lbfgs}
    return {"horizon": net.horizon, "epochs": net.epochs, "hidden": tuple(net.hidden),
            "lbfgs": s.paper_lbfgs}


def hidden_name(hidden) -> str:
    return "x".join(map(str, hidden))


def train_paper(dataset, problem, s: Settings):
    """train_conn with the settings of ``octoolbox reproduce paper_1d`` (plain CoNN)."""
    ps = paper_settings(s)
    return ot.train_conn(dataset, horizon=ps["horizon"], continuity_weight=0.0, problem=problem, epochs=ps["epochs"], hidden=ps["hidden"],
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

    return ["clip", "exact", "osqp"] + [n for n in OTHER_QP if n in qpsolvers.available_solvers]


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



def main_tree(ctx: Context, section: str):
    """A checkout of MAIN_COMMIT under the cache (a git worktree, made on first use), or None where git cannot
    make one (logged: ``section`` does without the comparison)."""
    import subprocess

    path = (ctx.cache / f"main-{MAIN_COMMIT}").resolve()
    if not (path / "octoolbox" / "__init__.py").is_file():
        proc = subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--force", str(path), MAIN_COMMIT],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            ctx.log(f"{section}: no checkout of {MAIN_COMMIT} ({proc.stderr.strip()[:120]}); the comparison with main "
                    "is not measured")
            return None
    return path


def run_in_tree(script: str, args=(), tree=None, stdin: str | None = None) -> dict:
    """Run ``script`` (Python source) in a fresh process on the octoolbox of ``tree`` (a main_tree checkout; None:
    this tree) and return the JSON object of its last stdout line, which must hold ``"octoolbox": ot.__file__``
    (checked: the process imported the octoolbox meant)."""
    import json
    import subprocess

    env = {**os.environ, **({"PYTHONPATH": str(tree)} if tree else {})}
    # cwd: the tree whose octoolbox is meant ("python -c" puts the cwd first on sys.path)
    proc = subprocess.run([sys.executable, "-c", script, *map(str, args)], input=stdin, capture_output=True, text=True,
                          env=env, cwd=str(tree or REPO))
    if proc.returncode != 0:
        raise RuntimeError(f"a benchmark subprocess failed (rc {proc.returncode}): {proc.stderr.strip()[-2000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    expected = Path(tree or REPO).resolve() / "octoolbox"
    if Path(out["octoolbox"]).resolve().parent != expected:
        raise RuntimeError(f"imported {out['octoolbox']}, expected the octoolbox of {expected.parent}")
    return out


def timed_dataset(problem, x0s, **kw):
    """(dataset, wall seconds, CPU seconds of this process and its reaped worker processes)."""
    before, start = os.times(), perf()
    dataset = ot.generate_dataset(problem, x0s, progress=False, **kw)
    wall, after = perf() - start, os.times()
    cpu = sum(getattr(after, k) - getattr(before, k) for k in ("user", "system", "children_user", "children_system"))
    return dataset, wall, cpu



def interior_states(dataset, count):
    """The reproduce study's unseen interior test states of paper_1d (the first ``count``)."""
    _, test_states = study("paper_1d")
    return test_states(count, dataset.x0)
