"""A study's CoNN trained again on its own data with changed settings (seeds, L-BFGS steps, ...) or with its
saturated co-states moved towards the saturation edge; before/after on the study's test states.

``--set KEY=VALUE`` overrides a training setting the model records (``meta["training"]``; VALUE read as JSON, so
``--set lbfgs_steps=2000``, ``--set hidden=[128,128]``); ``--seeds`` trains one model per seed. ``--margin M``
(continuous constrained data only) rewrites every stored co-state whose input is saturated, along the input
directions only (``lam + g (g'g)^-1 dq``, the state directions that no input moves kept): the box QP's linear term
``q = g(x)' lam - R u_t`` is moved from wherever it lies beyond the saturation edge ``q_E = -R u*`` (the term at
which the unconstrained minimiser is the bound itself) to at most ``M |q_E|`` beyond it, per input, so the input
the box QP gives is unchanged at every stored point; ``M = 0`` puts it on the edge. A co-state 50 times the edge
(van der Pol above the separatrix of its saturated loop) then asks a network for a step of ``(1 + M) |q_E|``
instead.

    octoolbox reproduce vanderpol --out out/vanderpol
    python -m benchmarks.retrain --out out/vanderpol --variant conn_con --dataset out/vanderpol/dataset_conn_con_aggregated.npz --seeds 0 1 2
    python -m benchmarks.retrain --out out/vanderpol --variant conn_con --dataset out/vanderpol/dataset_conn_con_aggregated.npz --set lbfgs_steps=2000 --seeds 0 1 2
    python -m benchmarks.retrain --out out/vanderpol --variant conn_con --dataset out/vanderpol/dataset_conn_con_aggregated.npz --margin 0
    python -m benchmarks.retrain ... --set descent_weight=0.01 --seeds 0 --save out/retrained   # keeps the model
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

import octoolbox as ot

from .refine import StudyTests

#: The training settings a model records (``meta["training"]``) that train_conn takes again.
RETRAIN = ("horizon", "continuity_weight", "hidden", "activation", "lqr_prior", "extrapolation", "epochs",
           "lbfgs_steps", "descent_weight", "descent_margin", "descent_states", "saturation_weight", "seed")


def retrain(model, data, problem, **overrides):
    """``train_conn`` on ``data`` with the settings ``model`` was trained with, ``overrides`` replacing some."""
    settings = {k: model.meta["training"][k] for k in RETRAIN if k in model.meta["training"]}
    return ot.train_conn(data, problem=problem, progress=False, **{**settings, **overrides})


def saturation_margin(data, problem, margin: float):
    """``data`` with its saturated co-states moved to at most ``margin |q_E|`` beyond the saturation edge (see the
    module docstring), and the fraction of stored points that moved."""
    from octoolbox.control.exact_qp import data_inputs

    M, N, nx = data.lam.shape
    X, L = data.x.reshape(-1, nx), data.lam.reshape(-1, nx)
    G = np.array(problem.pmp.g.map(len(X))(X.T)).reshape(nx, len(X), problem.nu).transpose(1, 0, 2)  # (K, nx, nu)
    q, u = data_inputs(problem, X, L)
    edge = -u @ problem.R.T  # q_E = -R u*
    beyond = edge - q  # zero where no bound is active
    cap = margin * np.abs(edge)
    dq = beyond - np.clip(beyond, -cap, cap)  # q_new = q_E - clip(beyond), so q_new - q = beyond - clip(beyond)
    moved = np.abs(dq).max(axis=1) > 0
    dlam = np.einsum("kij,kj->ki", G, np.linalg.solve(np.einsum("kij,kil->kjl", G, G), dq[..., None])[..., 0])
    return dataclasses.replace(data, lam=(L + dlam).reshape(M, N, nx)), float(moved.mean())


def _setting(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or key not in RETRAIN:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE with KEY one of {', '.join(RETRAIN)}, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{key}: VALUE must be JSON (e.g. 2000, [128,128], \"tanh\"): {exc}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    StudyTests.arguments(parser, "the model's training data")
    parser.add_argument("--set", dest="settings", action="append", type=_setting, default=[], metavar="KEY=VALUE",
                        help="a training setting to change (repeatable)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="train one model per seed")
    parser.add_argument("--save", type=Path, default=None, metavar="FOLDER",
                        help="write each trained model to FOLDER (VARIANT_seedK.pt, or VARIANT.pt without --seeds)")
    parser.add_argument("--margin", type=float, default=None,
                        help="move saturated co-states to at most MARGIN x |q_E| beyond the saturation edge")
    args = parser.parse_args(argv)
    model, tests = StudyTests.of(parser, args.out, args.variant, flag="--variant")
    problem = model.problem
    data = ot.CostateDataset.load(args.dataset, problem=problem)
    label, note = args.variant, ""
    if args.margin is not None:
        if args.margin < 0:
            parser.error(f"--margin: expected a number >= 0, got {args.margin}")
        if not data.constrained or data.sampled:
            parser.error(f"--margin: needs continuous constrained data (generate_dataset(..., constrained=True)); "
                         f"{args.dataset} is {'sampled' if data.sampled else 'unconstrained'}")
        data, moved = saturation_margin(data, problem, args.margin)
        label += f" margin {args.margin:g}"
        note = f"; {100 * moved:.1f} % of the stored co-states moved towards the saturation edge"
    overrides = dict(args.settings)
    label += "".join(f" {k}={json.dumps(v)}" for k, v in overrides.items())
    if label == args.variant and not args.seeds:  # nothing changed: the study's settings trained again
        label += " trained again"
    models = {args.variant: model}
    walls = []
    for seed in args.seeds or [None]:
        extra = {} if seed is None else {"seed": seed}
        start = time.perf_counter()
        trained = retrain(model, data, problem, **overrides, **extra)
        models[label + ("" if seed is None else f" seed={seed}")] = trained
        walls.append(time.perf_counter() - start)
        if args.save is not None:
            args.save.mkdir(parents=True, exist_ok=True)
            trained.save(args.save / f"{args.variant}{'' if seed is None else f'_seed{seed}'}.pt")
    print(f"{problem.name}: {args.variant} trained again on {len(data)} trajectories ({', '.join(f'{w:.0f} s' for w in walls)})"
          f"{note}; {len(tests.x0s)} test states of '{tests.section}'")
    tests.print_table(problem, models)
    # what select_conn would pick: each model's closed loops from the training data's own states (no test state)
    from octoolbox.network.selection import closed_loop_score

    scores = {label: closed_loop_score(m, data, problem, tol=tests.tol, T=tests.T) for label, m in models.items()}
    best = min(scores, key=lambda label: scores[label].score)
    print(f"closed-loop score on the training data's initial states (select_conn; {next(iter(scores.values())).states} states):")
    for label, s in scores.items():
        print(f"  {label}: score {s.score:.4f}, reach {100 * s.reached_fraction:.1f} %, median {100 * s.median_gap:+.3f} %, "
              f"p95 {100 * s.p95_gap:+.2f} %{'  <- chosen' if label == best else ''}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
