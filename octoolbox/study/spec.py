"""What a study declares: its states, network, bounded variant, runs and acceptance targets.

A study is plain data, declared next to its problem: a problem module under ``problems/``
(or a user's ``.py`` file) defines ``make_study() -> Study`` beside ``make_problem()``. The
study names no problem; :func:`~octoolbox.study.runner.reproduce` takes the problem from the
same module. Every state is a tuple of ``nx`` numbers, for any ``nx``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields, replace

import numpy as np

from ..validation import is_integer, is_number

__all__ = ["Network", "Run", "Study", "Target", "TestStates", "TrainingStates", "Variant"]

#: Quick mode (smoke runs): training states at most, epochs, test states, hidden layers, and
#: how many disturbance and sampled-data-limit runs are kept.
QUICK_TRAINING_STATES = 11
QUICK_EPOCHS = 3
QUICK_TESTS = 2
QUICK_HIDDEN = (16,)
QUICK_DISTURBANCE_RUNS = 1
QUICK_SAMPLED_LIMIT_RUNS = 2


def _state(value, what: str) -> tuple:
    """``value`` (a number or a sequence of numbers) as a tuple of floats."""
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=float))
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected a state (a sequence of numbers), got {value!r}") from None
    if arr.ndim != 1 or arr.size == 0 or not np.isfinite(arr).all():
        raise ValueError(f"{what}: expected a state of finite numbers, got {value!r}")
    return tuple(float(v) for v in arr)


def _states(values, what: str) -> tuple:
    return tuple(_state(v, f"{what}[{i}]") for i, v in enumerate(values))


def format_state(x0) -> str:
    """A state for printing: ``-4`` for one entry, ``(1, -2)`` for several (``:g`` each)."""
    text = ", ".join(f"{float(v):g}" for v in np.atleast_1d(x0))
    return text if np.size(x0) == 1 else f"({text})"


def state_tag(x0) -> str:
    """A state for file names: ``-4``, or ``1_-2`` for several entries."""
    return "_".join(f"{float(v):g}" for v in np.atleast_1d(x0))


# ------------------------------------------------------------------------------- states
@dataclass(frozen=True)
class TrainingStates:
    """The initial states of the training trajectories: a box and how to fill it.

    Parameters
    ----------
    low, high : tuple of float, shape (nx,)
        Corners of the box.
    num : int or tuple of int, optional
        Grid points per axis (an integer: the same on every axis); the grid includes the
        corners. Give exactly one of ``num``, ``random`` and ``sobol``.
    random : int, optional
        That many uniform random states (``box_random`` with ``seed``).
    sobol : int, optional
        That many points of a scrambled Sobol sequence (``scipy.stats.qmc``, ``seed``).
    seed : int
        Seed of the random or Sobol states.
    refine : TrainingStates, optional
        More states in a smaller box inside this one (e.g. a finer grid about the target,
        where a CoNN's gain must be accurate for the closed loop to settle), added to these.
    """

    low: tuple
    high: tuple
    num: int | tuple | None = None
    random: int | None = None
    sobol: int | None = None
    seed: int = 0
    refine: "TrainingStates | None" = None

    def __post_init__(self) -> None:
        low, high = _state(self.low, "training.low"), _state(self.high, "training.high")
        if len(low) != len(high) or any(lo >= hi for lo, hi in zip(low, high)):
            raise ValueError(f"training: expected low < high with one entry per state, got low {low}, high {high}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        given = [k for k in ("num", "random", "sobol") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"training: give exactly one of num (a grid), random or sobol, got {given or 'none'}")
        if isinstance(self.num, (list, tuple)):
            if len(self.num) != len(low):
                raise ValueError(f"training.num: expected {len(low)} counts (one per state), got {self.num}")
            object.__setattr__(self, "num", tuple(int(n) for n in self.num))
        if self.refine is not None:
            inner = self.refine
            if not isinstance(inner, TrainingStates) or inner.nx != len(low):
                raise ValueError(f"training.refine: expected TrainingStates with {len(low)} entries per state, got {inner!r}")
            if any(a < lo or b > hi for a, b, lo, hi in zip(inner.low, inner.high, low, high)):
                raise ValueError(f"training.refine: its box [{inner.low}, {inner.high}] must lie inside the training box "
                                 f"[{low}, {high}]")

    @property
    def nx(self) -> int:
        """Number of state entries."""
        return len(self.low)

    @property
    def counts(self) -> tuple | None:
        """Grid points per axis, or ``None`` for random and Sobol states."""
        if self.num is None:
            return None
        return self.num if isinstance(self.num, tuple) else (int(self.num),) * self.nx

    @property
    def count(self) -> int:
        """Number of training states (with the refinement's)."""
        counts = self.counts
        own = math.prod(counts) if counts is not None else int(self.random or self.sobol)
        return own + (self.refine.count if self.refine is not None else 0)

    def states(self) -> np.ndarray:
        """The training states, shape ``(count, nx)`` (a grid: ``box_grid``, last axis fastest),
        followed by the refinement's."""
        from ..data import box_grid, box_random

        if self.counts is not None:
            own = box_grid(self.low, self.high, list(self.counts))
        elif self.random is not None:
            own = box_random(self.low, self.high, int(self.random), seed=self.seed)
        else:
            from scipy.stats import qmc

            unit = qmc.Sobol(self.nx, scramble=True, seed=self.seed).random(int(self.sobol))
            own = qmc.scale(unit, self.low, self.high)
        return own if self.refine is None else np.vstack([own, self.refine.states()])

    def spacing(self) -> np.ndarray:
        """The distance between neighbouring training states along each axis, shape (nx,)
        (for random and Sobol states: that of a grid with as many points)."""
        width = np.array(self.high) - np.array(self.low)
        counts = self.counts
        if counts is None:
            own = self.count - (self.refine.count if self.refine is not None else 0)
            counts = (max(2, round(own ** (1.0 / self.nx))),) * self.nx
        return width / np.maximum(1, np.array(counts) - 1)

    def smaller(self, budget: int) -> "TrainingStates":
        """At most about ``budget`` states in the same box: a coarser grid (every axis alike),
        or ``budget`` random states where a grid of two points per axis would exceed it
        (without the refinement)."""
        per_axis = int(round(budget ** (1.0 / self.nx)))
        if per_axis >= 2:
            counts = tuple(min(n, per_axis) for n in (self.counts or (per_axis,) * self.nx))
            return TrainingStates(self.low, self.high, num=counts)
        return TrainingStates(self.low, self.high, random=min(budget, self.count), seed=self.seed)


@dataclass(frozen=True)
class TestStates:
    """Random test states in the training box, away from every training state.

    Parameters
    ----------
    count : int
        Number of states.
    seed : int
        Seed of ``numpy.random.default_rng``.
    min_distance : float
        A candidate is kept if, for every training state, its largest per-axis distance is
        above ``min_distance`` training spacings (:meth:`TrainingStates.spacing`).
    scale : float
        The states are uniform in the box scaled by ``scale`` about its centre (``1.25``: a
        box a quarter wider on every axis, mostly outside the training data).
    low, high : tuple of float, optional
        A box of their own (both or neither; default the training box), e.g. the part of the
        training box from which a bounded problem can reach the target.
    """

    count: int = 20
    seed: int = 1
    min_distance: float = 0.05
    scale: float = 1.0
    low: tuple | None = None
    high: tuple | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.count, (int, np.integer)) and self.count >= 1):
            raise ValueError(f"tests.count: expected a positive integer, got {self.count!r}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"tests.scale: expected a positive number (1.0: the training box), got {self.scale!r}")
        if (self.low is None) != (self.high is None):
            raise ValueError(f"tests: give both low and high (a box of their own) or neither (the training box), got "
                             f"low={self.low!r}, high={self.high!r}")
        if self.low is not None:
            low, high = (tuple(float(v) for v in np.atleast_1d(b)) for b in (self.low, self.high))
            if len(low) != len(high) or not all(np.isfinite(low + high)) or not all(a < b for a, b in zip(low, high)):
                raise ValueError(f"tests: low and high must have the same length, be finite and low < high entry by "
                                 f"entry, got low={self.low!r}, high={self.high!r}")
            object.__setattr__(self, "low", low)
            object.__setattr__(self, "high", high)

    def states(self, training: TrainingStates, train_x0: np.ndarray) -> np.ndarray:
        """The test states, shape ``(count, nx)``, drawn one at a time until ``count`` are kept."""
        rng = np.random.default_rng(self.seed)
        if self.low is not None and len(self.low) != training.nx:
            raise ValueError(f"tests: low/high have {len(self.low)} entries, the training box {training.nx}")
        low, high = (np.array(training.low), np.array(training.high)) if self.low is None else (
            np.array(self.low), np.array(self.high))
        centre, half = (low + high) / 2, self.scale * (high - low) / 2
        low, high = centre - half, centre + half
        spacing = training.spacing()
        train_x0 = np.asarray(train_x0, dtype=float).reshape(-1, training.nx)
        states = []
        while len(states) < self.count:
            x = rng.uniform(low, high)
            if train_x0.size == 0 or np.min(np.max(np.abs(train_x0 - x) / spacing, axis=1)) > self.min_distance:
                states.append(x)
        return np.array(states).reshape(-1, training.nx)


# ------------------------------------------------------------------------------ network
def _is_count(value) -> bool:
    """Whether ``value`` is an integer >= 0 (a bool is not)."""
    return is_integer(value) and value >= 0


#: Where a variant's closed-loop data aggregation draws its states (:class:`Variant`).
AGGREGATE_FROM = ("loops", "departures")
#: The training settings a :class:`Variant` alternative may replace.
ALTERNATIVE_KEYS = ("lbfgs_steps", "descent_weight", "saturation_weight")

#: ``Variant.alternatives`` of a continuous constrained variant by default: the same training with
#: the saturation condition (:mod:`octoolbox.network.saturation`) at weight 1, to select from.
SATURATION_ALTERNATIVE = ((("saturation_weight", 1.0),),)


@dataclass(frozen=True)
class Variant:
    """One trained CoNN: its name (file ``NAME.pt``, report key), continuity-loss weight and
    figure label; ``constrained=True`` trains it on the bounded problem's TPBVP
    (``generate_dataset(..., constrained=True)``) instead of the paper's unconstrained data,
    and it runs only on the bounded problem it serves; ``sampled=True`` trains it on the
    sampled problem's optimal trajectories and discrete co-states
    (``generate_dataset(..., sampled=True)``, with ``constrained`` the bounded sampled
    problem's), and its controller solves the sampled box QP. ``aggregate=k`` adds one round
    of closed-loop data aggregation (:mod:`octoolbox.study.aggregate`): ``k`` states visited
    by the trained model's closed loops from the training states are solved like its data,
    and the network is trained again on the union; ``aggregate_from`` says where they are
    drawn: ``"loops"`` uniformly from all the loops (:func:`~octoolbox.study.aggregate.closed_loop_states`),
    ``"departures"`` around where the loops that cost more than 1.1 times their optimum leave
    it (:func:`~octoolbox.study.aggregate.departure_states`). A tuple of counts makes as many
    rounds, each from the model the previous one trained, with a tuple of as many sources (or
    one for all): ``aggregate=(600, 400), aggregate_from=("loops", "departures")``
    (:attr:`aggregation` lists them). ``lbfgs_steps`` sets train_conn's L-BFGS
    polish for this network (None: train_conn's default); ``descent_weight`` the weight of its
    descent condition (:mod:`octoolbox.network.descent`; 0: none); ``saturation_weight`` the
    weight of its saturation condition (:mod:`octoolbox.network.saturation`; constrained variants
    only; 0: none). ``seeds=k`` trains the
    network that is kept (after the last aggregation round) ``k`` times, with train_conn's
    seeds ``0 .. k-1``, in up to ``reproduce``'s ``workers`` processes (each training runs one
    thread), and keeps the one whose closed loops from its training data's own
    initial states cost least against their stored optima
    (:func:`~octoolbox.network.selection.select_conn`; no test state is read).
    ``alternatives`` adds other training settings to select from, each a mapping of
    ``lbfgs_steps``, ``descent_weight`` and/or ``saturation_weight`` that replaces the variant's own:
    ``alternatives=({"descent_weight": 0.01, "lbfgs_steps": 2000},)`` trains the kept network
    with the variant's settings and with the descent condition, ``seeds`` times each, and keeps
    the cheapest closed loops of all (:attr:`candidates` lists the settings). ``None`` (the
    default) is :data:`SATURATION_ALTERNATIVE` for a continuous constrained variant without a
    saturation condition of its own (one more training, with ``saturation_weight=1``: on a
    pendulum no study was tuned on the selection kept it and the 95th percentile of the gaps
    went from +3777 % to +13 %; on van der Pol and paper_1d either training was within a seed's
    spread, on cart-pole's data the score keeps the one without it; BENCHMARKS.md), and no
    alternative otherwise; ``()`` trains the variant's own settings only."""

    name: str
    continuity_weight: float
    label: str
    constrained: bool = False
    sampled: bool = False
    aggregate: int | tuple = 0
    aggregate_from: str | tuple = "loops"
    lbfgs_steps: int | None = None
    descent_weight: float = 0.0
    saturation_weight: float = 0.0
    seeds: int = 1
    alternatives: tuple | None = None

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", self.name) or self.name == "expert":
            raise ValueError(f"variant name: expected an identifier other than 'expert', got {self.name!r}")
        counts, sources = self._rounds()
        if not counts or not all(_is_count(c) for c in counts):
            raise ValueError(f"variant {self.name!r}: aggregate expected a count >= 0 of closed-loop states, or a "
                             f"non-empty tuple of them (one per round), got {self.aggregate!r}")
        if not sources or any(not isinstance(f, str) or f not in AGGREGATE_FROM for f in sources):
            raise ValueError(f"variant {self.name!r}: aggregate_from expected one of "
                             f"{', '.join(map(repr, AGGREGATE_FROM))} or a tuple of them, got {self.aggregate_from!r}")
        if len(sources) not in (1, len(counts)):
            raise ValueError(f"variant {self.name!r}: aggregate_from names {len(sources)} sources for "
                             f"{len(counts)} rounds of aggregate = {self.aggregate!r}; give one source, or one per round")
        if self.lbfgs_steps is not None and not _is_count(self.lbfgs_steps):
            raise ValueError(f"variant {self.name!r}: lbfgs_steps expected None or a count >= 0 of L-BFGS "
                             f"iterations, got {self.lbfgs_steps!r}")
        for key in ("descent_weight", "saturation_weight"):
            w = getattr(self, key)
            if not is_number(w) or not np.isfinite(w) or w < 0:
                raise ValueError(f"variant {self.name!r}: {key} expected a finite number >= 0, got {w!r}")
        if self.saturation_weight > 0 and not self.constrained:
            raise ValueError(f"variant {self.name!r}: saturation_weight needs constrained data (the paper's "
                             f"unconstrained data have no active bound to learn); set constrained=True or "
                             f"saturation_weight=0, got {self.saturation_weight!r}")
        if not _is_count(self.seeds) or self.seeds < 1:
            raise ValueError(f"variant {self.name!r}: seeds expected a count >= 1 of trainings to select from, "
                             f"got {self.seeds!r}")
        if self.alternatives is not None:
            object.__setattr__(self, "alternatives", self._checked_alternatives())

    def _checked_alternatives(self) -> tuple:
        """``alternatives`` validated (each entry checked as the field it replaces) and frozen to
        ``((key, value), ...)`` tuples, so that a Variant stays hashable."""
        entries = self.alternatives
        if not isinstance(entries, (tuple, list)):
            raise ValueError(f"variant {self.name!r}: alternatives expected a tuple of mappings of "
                             f"{', '.join(ALTERNATIVE_KEYS)} (or None, the default), got {entries!r}")
        frozen = []
        for i, entry in enumerate(entries):
            try:
                items = dict(entry) if isinstance(entry, (dict, tuple, list)) else None
            except (TypeError, ValueError):  # a tuple that is not of (key, value) pairs
                items = None
            if not items or set(items) - set(ALTERNATIVE_KEYS):
                raise ValueError(f"variant {self.name!r}: alternatives[{i}] expected a non-empty mapping of "
                                 f"{', '.join(ALTERNATIVE_KEYS)}, got {entry!r}; e.g. alternatives="
                                 "({'descent_weight': 0.01, 'lbfgs_steps': 2000},)")
            replace(self, alternatives=(), **items)  # each value checked as the field it replaces
            frozen.append(tuple(sorted(items.items())))
        return tuple(frozen)

    @property
    def candidates(self) -> tuple:
        """The training settings the kept network is selected from: the variant's own
        ``{"lbfgs_steps": ..., "descent_weight": ..., "saturation_weight": ...}`` first, then each
        alternative over them."""
        own = {"lbfgs_steps": self.lbfgs_steps, "descent_weight": float(self.descent_weight),
               "saturation_weight": float(self.saturation_weight)}
        entries = self.alternatives
        if entries is None:  # the default (class docstring)
            wanted = self.constrained and not self.sampled and self.saturation_weight == 0
            entries = SATURATION_ALTERNATIVE if wanted else ()
        return (own,) + tuple({**own, **dict(entry)} for entry in entries)

    def _rounds(self) -> tuple[tuple, tuple]:
        """``aggregate`` and ``aggregate_from`` as tuples (one entry each where a single value is given)."""
        as_tuple = lambda value: value if isinstance(value, tuple) else (value,)  # noqa: E731
        return as_tuple(self.aggregate), as_tuple(self.aggregate_from)

    @property
    def aggregation(self) -> tuple:
        """The rounds of closed-loop data aggregation, ``((source, count), ...)``; empty for none."""
        counts, sources = self._rounds()
        if len(sources) == 1:
            sources = sources * len(counts)
        return tuple((f, int(c)) for f, c in zip(sources, counts) if c)


#: The paper's two networks: without and with the continuity loss.
PAPER_VARIANTS = (Variant("conn", 0.0, "CoNN"), Variant("conn_cl", 1.0, "CoNN (cl)"))


@dataclass(frozen=True)
class Network:
    """The networks to train: hidden layers, predicted co-states (horizon), epochs, variants."""

    hidden: tuple = (64, 64)
    horizon: int = 11
    epochs: int = 100
    variants: tuple = PAPER_VARIANTS

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        names = [v.name for v in self.variants]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"network.variants: expected at least one variant, names unique, got {names}")


# ------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Run:
    """One closed loop from ``x0``, on the bounded problem when ``bounded``."""

    x0: tuple
    bounded: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "x0", _state(self.x0, "run.x0"))
        object.__setattr__(self, "bounded", bool(self.bounded))


def _runs(values, what: str) -> tuple:
    out = []
    for i, v in enumerate(values):
        if isinstance(v, Run):
            out.append(v)
        elif isinstance(v, (tuple, list)) and len(v) == 2 and isinstance(v[1], (bool, np.bool_)):
            out.append(Run(v[0], bool(v[1])))
        else:
            out.append(Run(_state(v, f"{what}[{i}]")))
    return tuple(out)


# ----------------------------------------------------------------------------- targets
_OPS = {"<=": lambda a, b: a <= b, ">=": lambda a, b: a >= b, "<": lambda a, b: a < b, ">": lambda a, b: a > b,
        "==": lambda a, b: a == b}
_WORDS = ("reported", "non-empty")
_CLAUSE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\.([A-Za-z_][A-Za-z0-9_]*)\s*"
                     r"(?:(<=|>=|==|<|>)\s*(\S+)|(reported|non-empty))\s*$")


@dataclass(frozen=True)
class Clause:
    """One parsed comparison of a :class:`Target`."""

    section: str
    metric: str
    op: str
    threshold: object
    threshold_text: str

    def holds(self, value) -> bool:
        """Whether ``value`` meets the clause (``reported`` always does; NaN never compares)."""
        if self.op == "reported":
            return True
        if self.op == "non-empty":
            return bool(value)
        try:
            return bool(_OPS[self.op](value, self.threshold))
        except TypeError:
            return False

    @property
    def shown(self) -> str:
        if self.op in _WORDS:
            return self.op
        if self.op == "==" and isinstance(self.threshold, bool):
            return self.threshold_text
        return f"{self.op} {self.threshold_text}"


@dataclass(frozen=True)
class Target:
    """An acceptance criterion: a condition on metrics the runner computes, and its row text.

    Parameters
    ----------
    condition : str
        ``"SECTION.METRIC OP THRESHOLD"``, several joined by ``" and "``, or
        ``"SECTION.METRIC reported"`` (a row that always passes) or
        ``"SECTION.variants_passing non-empty"`` (the variants whose earlier rows of that
        section all passed). ``OP`` is one of ``<=, >=, <, >, ==``; ``THRESHOLD`` a number
        or ``True``/``False``. Sections and metrics: see :mod:`octoolbox.study.report`.
    text : str
        The row's criterion, formatted with ``{variant}``, ``{x0}``, ``{n}`` (test states),
        ``{settle_tol}``, ``{bounded_note}`` (``" (constrained)"`` for a bounded run) and
        the numbers of the section's row and variant (e.g. ``{final_distance:.1e}``).
    shown : str, optional
        The target as printed (default: the first clause's ``OP THRESHOLD`` as written).
    order : {"variant", "state"}
        For sections with one row per state: ``"variant"`` lists every state of a variant
        before the next variant, ``"state"`` every variant of a state (and every target of a
        run of consecutive targets of the same section and order) before the next state.
    variants : tuple of str, optional
        The variants the target applies to (default: every variant), e.g. a threshold that
        only the constrained-data CoNN is held to.

    The row's value is that of the first clause's metric.
    """

    condition: str
    text: str
    shown: str | None = None
    order: str = "variant"
    variants: tuple | None = None
    clauses: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.order not in ("variant", "state"):
            raise ValueError(f"target order: expected 'variant' or 'state', got {self.order!r}")
        if self.variants is not None:
            if isinstance(self.variants, str) or not all(isinstance(v, str) for v in self.variants):
                raise TypeError(f"target variants: expected a tuple of variant names, got {self.variants!r}")
            object.__setattr__(self, "variants", tuple(self.variants))
        clauses = []
        for part in self.condition.split(" and "):
            m = _CLAUSE.match(part)
            if m is None:
                raise ValueError(f"target condition: cannot read {part!r} in {self.condition!r}; expected "
                                 "'SECTION.METRIC <= NUMBER' (or >=, <, >, ==, 'reported', 'non-empty')")
            section, metric, op, text, word = m.groups()
            if word:
                clauses.append(Clause(section, metric, word, None, word))
                continue
            if text in ("True", "False"):
                threshold = text == "True"
            else:
                try:
                    threshold = float(text)
                except ValueError:
                    raise ValueError(f"target condition: threshold {text!r} in {self.condition!r} is not a number "
                                     "or True/False") from None
            clauses.append(Clause(section, metric, op, threshold, text))
        if len({c.section for c in clauses}) != 1:
            raise ValueError(f"target condition: every clause of {self.condition!r} must name the same section")
        object.__setattr__(self, "clauses", tuple(clauses))

    @property
    def section(self) -> str:
        """The report section the target reads."""
        return self.clauses[0].section

    @property
    def target_text(self) -> str:
        """The target as printed in the acceptance table."""
        return self.shown if self.shown is not None else self.clauses[0].shown


# ------------------------------------------------------------------------------- study
@dataclass(frozen=True)
class Study:
    """Everything one reproduction runs and checks; see :mod:`octoolbox.study`.

    Parameters
    ----------
    training : TrainingStates
        The initial states of the training data.
    network : Network
        Layers, horizon, epochs and the variants (continuity weights) to train.
    tests : TestStates
        Random states in the training box, away from the training states (the interior).
    wide : TestStates, optional
        More test states in a larger box (``TestStates(scale=1.25)``), run unbounded (section
        ``wide``): how the CoNNs do beyond their data.
    expert_runs : int, optional
        ``None`` (default): the expert in the loop runs from every test state and is the
        reference of the gaps. An integer ``k`` (for problems whose expert is too slow to run
        from hundreds of states): the expert in the loop runs from the first ``k`` states of
        each test set (``tests``, ``wide``, the bounded tests), its gaps are over those, and
        every test state is also measured against the optimal value ``J*(x0)`` of the
        open-loop problem (``solve_indirect`` from ``x0`` over the horizon ``T``; the closed
        loops then last ``T`` too): the ``*_vs_optimum`` numbers. ``J*`` is a lower reference
        (no zero-order-hold closed loop beats it; ``expert_vs_optimum_median`` says by how
        much the expert misses it), and the bounded tests' reach and bound activity use it.
    unseen : tuple of states
        States outside the training box.
    u_min, u_max : float or tuple of float, optional
        The input bounds of the bounded variant, ``problem.replace(u_min=..., u_max=...)``;
        needed by ``bounded``, ``bounded_tests`` and bounded runs.
    bounded : tuple of states
        Single states run on the bounded problem, next to its direct-collocation solution.
    bounded_tests : bool, int or TestStates
        Also run every test state (``True``) or the first ``bounded_tests`` test states on the
        bounded problem; or a :class:`TestStates` of their own (e.g. in the part of the box
        from which the bounded problem can reach the target).
    wide_bounded : TestStates, optional
        Test states run on the bounded problem (section ``wide_constrained``), typically in a
        larger box (``TestStates(scale=1.25)``): how the constrained data change the gaps
        beyond the training data. The expert and the limits run there as on the other sets.
    active_time : float
        Section ``interior_constrained`` also reports its numbers over the states whose
        reference input lies on a bound for at least ``active_time`` seconds (``*_active``).
    disturbance : tuple of Run
        Runs under the paper's disturbances (``paper_disturbance``).
    sampled_limit : tuple of Run
        States whose sampled-data limit (best zero-order-hold input sequence) is computed.
    limit_runs : int, optional
        The sampled-data limit is also computed from the first ``limit_runs`` states of each
        test set (on the problem that set runs on), and every variant's gaps are measured
        against it too (``*_vs_limit``): the reference of a variant trained on sampled data.
    settle_tol : float
        ``|x(T) - x_target|`` below which a run has reached the target.
    sim_T : float, optional
        Closed-loop duration (default: the problem's horizon ``T``).
    targets : tuple of Target
        The acceptance criteria, in the order of the printed table.
    """

    training: TrainingStates
    network: Network = Network()
    tests: TestStates = TestStates()
    wide: TestStates | None = None
    expert_runs: int | None = None
    unseen: tuple = ()
    u_min: float | tuple | None = None
    u_max: float | tuple | None = None
    bounded: tuple = ()
    bounded_tests: bool | int | TestStates = False
    wide_bounded: TestStates | None = None
    active_time: float = 0.2
    disturbance: tuple = ()
    sampled_limit: tuple = ()
    limit_runs: int | None = None
    settle_tol: float = 1e-4
    sim_T: float | None = None
    targets: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "unseen", _states(self.unseen, "unseen"))
        object.__setattr__(self, "bounded", _states(self.bounded, "bounded"))
        object.__setattr__(self, "disturbance", _runs(self.disturbance, "disturbance"))
        object.__setattr__(self, "sampled_limit", _runs(self.sampled_limit, "sampled_limit"))
        object.__setattr__(self, "targets", tuple(self.targets))
        nx = self.training.nx
        for what, states in (("unseen", self.unseen), ("bounded", self.bounded),
                             ("disturbance", [r.x0 for r in self.disturbance]),
                             ("sampled_limit", [r.x0 for r in self.sampled_limit])):
            for x0 in states:
                if len(x0) != nx:
                    raise ValueError(f"{what}: state {x0} has {len(x0)} entries, the training box {nx}")
        wants_bounds = (self.bounded or self.bounded_tests or self.wide_bounded is not None
                        or any(r.bounded for r in self.disturbance + self.sampled_limit)
                        or any(v.constrained for v in self.network.variants))
        if wants_bounds and self.u_min is None and self.u_max is None:
            raise ValueError("study: bounded runs are declared but no u_min/u_max; give the bounds of the bounded variant")
        if self.expert_runs is not None and not (isinstance(self.expert_runs, (int, np.integer))
                                                 and not isinstance(self.expert_runs, bool) and self.expert_runs >= 0):
            raise ValueError(f"expert_runs: expected None or a count >= 0 of test states, got {self.expert_runs!r}")
        if self.limit_runs is not None and not (isinstance(self.limit_runs, (int, np.integer))
                                                and not isinstance(self.limit_runs, bool) and self.limit_runs >= 0):
            raise ValueError(f"limit_runs: expected None or a count >= 0 of test states, got {self.limit_runs!r}")
        if not isinstance(self.bounded_tests, TestStates) and (
                not isinstance(self.bounded_tests, (bool, np.bool_, int, np.integer)) or self.bounded_tests < 0):
            raise ValueError(f"bounded_tests: expected True, False, a count of test states or TestStates, got "
                             f"{self.bounded_tests!r}")
        for what in ("wide", "wide_bounded"):
            value = getattr(self, what)
            if value is not None and not isinstance(value, TestStates):
                raise TypeError(f"{what}: expected TestStates (e.g. TestStates(count=100, scale=1.25)), got {value!r}")
        names = [v.name for v in self.network.variants]
        for t in self.targets:
            if not isinstance(t, Target):
                raise TypeError(f"targets: expected Target entries, got {type(t).__name__}")
            unknown = [v for v in t.variants or () if v not in names]
            if unknown:
                raise ValueError(f"target {t.condition!r}: variants {unknown} are not among the study's variants {names}")

    @property
    def nx(self) -> int:
        """Number of state entries."""
        return self.training.nx

    def bounded_states(self, tests: np.ndarray, train_x0: np.ndarray) -> np.ndarray:
        """The states run on the bounded problem: all or the first ``bounded_tests`` of ``tests``
        (the interior test states), or those of ``bounded_tests`` when it is a TestStates."""
        if isinstance(self.bounded_tests, TestStates):
            return self.bounded_tests.states(self.training, train_x0)
        if isinstance(self.bounded_tests, (bool, np.bool_)):
            return tests if self.bounded_tests else tests[:0]
        return tests[: int(self.bounded_tests)]

    @property
    def has_bounds(self) -> bool:
        """Whether the study declares a bounded variant."""
        return self.u_min is not None or self.u_max is not None

    def bounded_problem(self, problem):
        """``problem`` with the study's input bounds (``problem.replace(u_min=..., u_max=...)``)."""
        if not self.has_bounds:
            raise ValueError("study: no u_min/u_max declared; the study has no bounded variant")
        return problem.replace(u_min=self.u_min, u_max=self.u_max)

    def quick(self) -> "Study":
        """A smoke-run copy: fewer training states, epochs, test states and runs, a small network
        (polished with train_conn's default L-BFGS steps)."""
        net = replace(self.network, epochs=min(self.network.epochs, QUICK_EPOCHS), hidden=QUICK_HIDDEN,
                      variants=tuple(replace(v, lbfgs_steps=None) for v in self.network.variants))
        return replace(self, training=self.training.smaller(QUICK_TRAINING_STATES), network=net,
                       tests=replace(self.tests, count=min(self.tests.count, QUICK_TESTS)),
                       wide=None if self.wide is None else replace(self.wide, count=min(self.wide.count, QUICK_TESTS)),
                       wide_bounded=(None if self.wide_bounded is None
                                     else replace(self.wide_bounded, count=min(self.wide_bounded.count, QUICK_TESTS))),
                       bounded_tests=(replace(self.bounded_tests, count=min(self.bounded_tests.count, QUICK_TESTS))
                                      if isinstance(self.bounded_tests, TestStates) else self.bounded_tests),
                       expert_runs=None if self.expert_runs is None else min(self.expert_runs, 1),
                       limit_runs=None if self.limit_runs is None else min(self.limit_runs, 1),
                       disturbance=self.disturbance[:QUICK_DISTURBANCE_RUNS],
                       sampled_limit=self.sampled_limit[:QUICK_SAMPLED_LIMIT_RUNS])

    def as_dict(self) -> dict:
        """The study as plain data (for ``report.json``)."""
        def plain(value):
            if isinstance(value, Target):
                return {"condition": value.condition, "text": value.text, "shown": value.shown, "order": value.order,
                        "variants": None if value.variants is None else list(value.variants)}
            if hasattr(value, "__dataclass_fields__"):
                return {f.name: plain(getattr(value, f.name)) for f in fields(value) if f.init}
            if isinstance(value, (tuple, list)):
                return [plain(v) for v in value]
            return value

        return plain(self)
