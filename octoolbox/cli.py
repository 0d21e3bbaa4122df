"""The ``octoolbox`` command line.

Every user error (unknown problem, missing file, bad numbers) exits with status 2 and a
one-line message on stderr, without a traceback.
"""

from __future__ import annotations

import argparse
import ast
import sys

import numpy as np

from .exceptions import OctoolboxError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other user error
        self.exit(2, f"octoolbox: error: {message}\n")


def _numbers(text: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.replace(",", " ").split()], dtype=float)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    if values.size == 0 or not np.isfinite(values).all():
        raise argparse.ArgumentTypeError(f"expected finite numbers separated by commas, got {text!r}")
    return values


def _option(text: str) -> tuple:
    """``KEY=VALUE`` of ``--option``: the value a Python literal (``400``, ``True``, ``(1, 2)``), else the string."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip().isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE with KEY a make_study argument name, got {text!r}")
    try:
        parsed = ast.literal_eval(value.strip())
    except (ValueError, SyntaxError):
        parsed = value.strip()
    return key.strip(), parsed


def _load(args, **extra):
    from .library import load_problem

    options = dict(extra)
    if getattr(args, "constrained", False):
        options["constrained"] = True
    return _with_bounds(args, load_problem(args.problem, **options))


def _with_bounds(args, problem):
    """``problem`` with the bounds of ``--u-max`` / ``--u-min``, where given."""
    if getattr(args, "u_max", None) is not None or getattr(args, "u_min", None) is not None:
        u_max = args.u_max
        u_min = args.u_min if args.u_min is not None else (-u_max if u_max is not None else None)
        problem = problem.replace(u_min=u_min, u_max=u_max)
    return problem


def _model_and_problem(args):
    """The model of ``--model`` and the problem to control: ``--problem`` when named, else the
    problem the model stores (with ``--u-max`` / ``--u-min`` overriding its bounds)."""
    if args.problem:
        problem = _load(args)
        from .network import CoNN  # torch takes seconds to import: only once the arguments are good

        return CoNN.load(args.model, problem), problem
    if getattr(args, "constrained", False):
        raise ValueError("--constrained: selects a library problem's bounded variant; name the problem with --problem, "
                         "or give the bounds of the model's own problem with --u-max / --u-min")
    from .network import CoNN

    model = CoNN.load(args.model)
    if model.problem is None:
        raise ValueError(f"--problem: the model file {args.model!r} stores no problem (it was saved by an older "
                         "octoolbox); name its problem with --problem NAME or the path of its .py file")
    return model, _with_bounds(args, model.problem)


def _cmd_problems(args) -> int:
    from .library import list_problems, load_problem

    for name in list_problems():
        p = load_problem(name)
        print(f"{name:<20} nx={p.nx} nu={p.nu} T={p.T:g} dt={p.dt:g}  R diagonal: {p.R_is_diagonal}")
    return 0


def _cmd_compare(args) -> int:
    from .compare import compare

    problem = _load(args)
    x0 = args.x0 if args.x0 is not None else np.ones(problem.nx)
    figure = args.figure or f"compare_{problem.name}.png"
    cmp = compare(problem, x0, N=args.N, figure=figure, indirect_options={"tol": args.tol})
    print(f"figure written to {figure}")
    return 0 if cmp.indirect.success and cmp.direct.success else 1


def _cmd_reproduce(args) -> int:
    from .study.runner import reproduce

    report = reproduce(args.problem, args.out, quick=args.quick, workers=args.workers, reuse=args.reuse,
                       cache=args.cache, progress=not args.no_progress, options=dict(args.option or ()))
    print(f"artifacts written to {args.out}")
    return 0 if all(row["pass"] for row in report["acceptance"]) or args.quick else 1


def _cmd_dataset(args) -> int:
    from .data import box_grid, box_random, generate_dataset

    problem = _load(args)
    for arg in ("low", "high"):
        if getattr(args, arg).size not in (1, problem.nx):
            expected = "1 number" if problem.nx == 1 else f"1 or {problem.nx} numbers"
            raise ValueError(f"--{arg}: expected {expected} for problem {problem.name!r}, got "
                             f"{getattr(args, arg).size}; give one number per state, or one for all")
    low = args.low if args.low.size == problem.nx else np.full(problem.nx, args.low[0])
    high = args.high if args.high.size == problem.nx else np.full(problem.nx, args.high[0])
    if args.random:
        x0s = box_random(low, high, args.random, seed=args.seed)
    else:
        x0s = box_grid(low, high, args.num)
    dataset = generate_dataset(problem, x0s, workers=args.workers, progress=not args.no_progress,
                               checkpoint=args.checkpoint)
    path = dataset.save(args.out)
    print(f"{len(dataset)} trajectories ({len(dataset.failures)} failed solves left out) written to {path}")
    return 0


def _cmd_train(args) -> int:
    from .data import CostateDataset

    dataset = CostateDataset.load(args.dataset)
    problem = _load(args) if args.problem else None
    from .network import train_conn  # torch takes seconds to import: only once the arguments are good
    model = train_conn(dataset, horizon=args.horizon, continuity_weight=args.continuity, problem=problem,
                       epochs=args.epochs, seed=args.seed, progress=not args.no_progress)
    path = model.save(args.out)
    print(f"model written to {path} (best validation loss {model.meta['training']['best_val_loss']:.3e}, "
          f"{model.meta['training']['wall_time_s']:.1f} s)")
    return 0


def _cmd_simulate(args) -> int:
    from .control import CoNNController, ExpertController
    from .simulate import paper_disturbance, simulate
    from .validation import check_x0

    model, problem = _model_and_problem(args)
    x0 = check_x0(problem, args.x0) if args.x0 is not None else np.ones(problem.nx)
    disturbance = paper_disturbance() if args.disturbance == "paper" else None
    runs = {"CoNN": simulate(problem, CoNNController(model, problem, qp=args.qp), x0, T=args.T, disturbance=disturbance)}
    if args.expert:
        runs["expert"] = simulate(problem, ExpertController(problem), x0, T=args.T, disturbance=disturbance)
    print(f"{problem.name}, x0 = {np.array2string(np.asarray(x0), precision=4)}, T = {runs['CoNN'].T:g} s, "
          f"dt = {runs['CoNN'].dt:g} s{', paper disturbance' if disturbance else ''}")
    print(f"  {'controller':<10} {'cost J':>14} {'|x(T) - x_t|':>13} {'bounds held':>12} {'p50 step [us]':>14}")
    for label, run in runs.items():
        print(f"  {label:<10} {run.cost:>14.8g} {run.final_distance:>13.3e} {str(run.bounds_held):>12} "
              f"{1e6 * np.median(run.controller_time):>14.1f}")
    if args.expert:
        gap = (runs["CoNN"].cost - runs["expert"].cost) / runs["expert"].cost
        print(f"  gap (J_CoNN - J_expert) / J_expert = {gap:+.3e}")
    if args.figure:
        import matplotlib.pyplot as plt

        fig = None
        for label, run in runs.items():
            fig = run.plot(axes=None if fig is None else fig.axes, label=label)
        fig.savefig(args.figure, dpi=120)
        plt.close(fig)
        print(f"figure written to {args.figure}")
    return 0 if runs["CoNN"].success else 1


def _cmd_export(args) -> int:
    from .export import export_controller

    model, problem = _model_and_problem(args)
    try:
        files = export_controller(model, problem, args.to, args.out, qp=args.qp, source=args.model)
    except (ImportError, RuntimeError) as exc:  # a missing onnx extra or C compiler: a user error too
        print(f"octoolbox: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print(f"{len(files)} files written to {args.out}: {', '.join(f.name for f in files)} (see README.md)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="octoolbox", description="Optimal control with co-state neural networks.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("problems", help="list the problem library")
    p.set_defaults(run=_cmd_problems)

    p = sub.add_parser("compare", help="solve a problem indirectly and directly and compare")
    p.add_argument("problem", help="library name (see `octoolbox problems`) or path of a .py file")
    p.add_argument("--x0", type=_numbers, help="initial state, comma separated (default: ones)")
    p.add_argument("--constrained", action="store_true", help="use the problem's constrained variant")
    p.add_argument("--u-max", type=float, help="symmetric input bound (overrides the problem's)")
    p.add_argument("--u-min", type=float, help="lower input bound (default -u_max)")
    p.add_argument("--N", type=int, help="direct grid intervals (default T/dt)")
    p.add_argument("--tol", type=float, default=1e-6, help="solve_bvp tolerance (default 1e-6)")
    p.add_argument("--figure", help="figure path (default compare_PROBLEM.png)")
    p.set_defaults(run=_cmd_compare)

    p = sub.add_parser("reproduce", help="a problem's study end to end (data, its CoNNs, closed loops, report, figures)")
    p.add_argument("problem", help="study name (see `octoolbox problems`) or path of a .py file that defines "
                   "make_problem and make_study")
    p.add_argument("--out", default="out/reproduce", help="output folder (default out/reproduce)")
    p.add_argument("--quick", action="store_true", help="a smoke run with tiny data and training")
    p.add_argument("--reuse", action="store_true", help="reuse the dataset and models in --out made with the same settings (a variant whose "
                   "seeds or alternatives alone changed keeps its aggregation rounds' data)")
    p.add_argument("--workers", type=int, help="processes for data and expert runs (default: all cores)")
    p.add_argument("--cache", help="folder of cached expert runs, sampled-data limits and direct solutions, keyed by "
                   "problem fingerprint (default OUT/references)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--option", action="append", type=_option, metavar="KEY=VALUE",
                   help="a keyword argument of the study's make_study (a Python literal, else a string); repeatable")
    p.set_defaults(run=_cmd_reproduce)

    p = sub.add_parser("dataset", help="generate optimal trajectories (unconstrained TPBVPs) for training")
    p.add_argument("problem", help="library name or path of a .py file")
    p.add_argument("--out", required=True, help="dataset file (.npz)")
    p.add_argument("--low", type=_numbers, required=True, help="lower corner of the box of initial states")
    p.add_argument("--high", type=_numbers, required=True, help="upper corner")
    p.add_argument("--num", type=int, default=11, help="grid points per dimension (default 11)")
    p.add_argument("--random", type=int, help="draw this many uniform random states instead of a grid")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, help="local processes (default: all cores)")
    p.add_argument("--checkpoint", help="folder for finished chunks: a killed run started again with the same "
                   "arguments resumes without re-solving them")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_dataset)

    p = sub.add_parser("train", help="train a CoNN on a dataset")
    p.add_argument("dataset", help="dataset file written by `octoolbox dataset`")
    p.add_argument("--out", required=True, help="model file (.pt)")
    p.add_argument("--problem", help="the dataset's problem (default: the problem stored in the dataset)")
    p.add_argument("--horizon", type=int, default=11, help="predicted co-states n (default 11)")
    p.add_argument("--continuity", type=float, default=0.0, help="continuity-loss weight (default 0)")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=_cmd_train, constrained=False)

    p = sub.add_parser("simulate", help="run a trained CoNN in closed loop")
    p.add_argument("problem", nargs="?", help="library name or path of a .py file (default: the problem stored in the model)")
    p.add_argument("--model", required=True, help="model file (.pt)")
    p.add_argument("--x0", type=_numbers, help="initial state, comma separated (default: ones)")
    p.add_argument("--constrained", action="store_true", help="use the problem's constrained variant")
    p.add_argument("--u-max", type=float, help="symmetric input bound (overrides the problem's)")
    p.add_argument("--u-min", type=float, help="lower input bound (default -u_max)")
    p.add_argument("--qp", default="osqp", help="box-QP backend: osqp (default), clip, or a qpsolvers name")
    p.add_argument("--T", type=float, help="duration (default: the problem's horizon)")
    p.add_argument("--disturbance", choices=["none", "paper"], default="none")
    p.add_argument("--expert", action="store_true", help="also run the expert in the loop and report the gap")
    p.add_argument("--figure", help="write a figure of the run(s)")
    p.set_defaults(run=_cmd_simulate)

    p = sub.add_parser("export", help="export a trained CoNN controller: C code, ONNX, or a CasADi Function")
    p.add_argument("model", help="model file (.pt) written by `octoolbox train`")
    p.add_argument("--problem", help="library name or path of a .py file (default: the problem stored in the model)")
    p.add_argument("--to", required=True, choices=["c", "onnx", "casadi"],
                   help="c: C code, shared library and harness; onnx: the network; casadi: controller.casadi")
    p.add_argument("--out", required=True, help="output folder (gets a README.md saying how to call the files)")
    p.add_argument("--constrained", action="store_true", help="use the problem's constrained variant")
    p.add_argument("--u-max", type=float, help="symmetric input bound (overrides the problem's)")
    p.add_argument("--u-min", type=float, help="lower input bound (default -u_max)")
    p.add_argument("--qp", default="auto", choices=["auto", "clip", "enumerate"],
                   help="box-QP method in the exported controller (default auto: clip when exact, else enumerate)")
    p.set_defaults(run=_cmd_export)
    return parser


#: Options whose value is a list of numbers, which may start with a minus sign.
_NUMBER_OPTIONS = ("--x0", "--low", "--high", "--u-max", "--u-min")


def _attach_negative_values(argv: list[str]) -> list[str]:
    """``--x0 -1,0.5`` as ``--x0=-1,0.5``: argparse takes a value starting with ``-`` for an
    option unless it looks like one plain negative number."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in _NUMBER_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-") and len(argv[i + 1]) > 1:
            try:
                _numbers(argv[i + 1])
            except argparse.ArgumentTypeError:
                pass  # not numbers: leave it to argparse (it reports the missing value)
            else:
                out.append(f"{token}={argv[i + 1]}")
                i += 2
                continue
        out.append(token)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``octoolbox`` console script."""
    parser = build_parser()
    args = parser.parse_args(_attach_negative_values(list(sys.argv[1:] if argv is None else argv)))
    try:
        return int(args.run(args))
    except (OctoolboxError, ValueError, TypeError, OSError, LookupError) as exc:  # OSError: unwritable --out, ...
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"octoolbox: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
