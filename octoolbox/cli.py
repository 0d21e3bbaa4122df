"""The ``octoolbox`` command line.

Every user error (unknown problem, missing file, bad numbers) exits with status 2 and a
one-line message on stderr, without a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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


def _load(args, **extra):
    from .library import load_problem

    options = dict(extra)
    if getattr(args, "constrained", False):
        options["constrained"] = True
    problem = load_problem(args.problem, **options)
    if getattr(args, "u_max", None) is not None or getattr(args, "u_min", None) is not None:
        u_max = args.u_max
        u_min = args.u_min if args.u_min is not None else (-u_max if u_max is not None else None)
        problem = problem.replace(u_min=u_min, u_max=u_max)
    return problem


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
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``octoolbox`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except (OctoolboxError, ValueError, TypeError, FileNotFoundError, LookupError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"octoolbox: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
