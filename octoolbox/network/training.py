r"""Training a :class:`~octoolbox.CoNN` on optimal trajectories.

The loss (:mod:`octoolbox.network.loss`), per window, in *scaled* units: the prediction
error of the ``n`` co-states and, weighted by ``continuity_weight``, the continuity defect of
each step ``j -> j + 1`` of the problem's state/co-state ODE between the data's state and the
prediction (by default against a fourth-order quadrature over the window's nodes, RK4 on request).

Optimisation: Adam on mini-batches with cosine learning-rate decay, the best validation
checkpoint kept, early stopping, then an optional full-batch L-BFGS polish that is kept only
if it improves the validation loss. Validation windows come from held-out trajectories.

The Adam loop is built for throughput: the windows' loss scales are computed once, each
epoch gathers the training windows in its random order once (every batch is then a
contiguous slice), the loss and its gradient in the predictions are one autograd node
(:mod:`octoolbox.network.loss`), Adam is torch's fused kernel called directly with its
learning rate set as a number (``_Adam``), the running losses stay on the device and are
summed once per epoch (no synchronisation per step) and the validation pass runs under
``torch.inference_mode``.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
import warnings

import casadi as ca
import numpy as np
import scipy.linalg
import torch

from ..exceptions import UnsupportedProblemError
from ..lqr import lqr
from ..solvers.indirect import EPS_SCHEDULE
from ..validation import is_integer, is_number
from .conn import CoNN
from .loss import SCHEMES, WindowLoss as _Loss

__all__ = ["train_conn", "plot_history"]


def _resolve_problem(dataset, problem):
    """The problem to train for (as given, bounds included): ``problem``, else the dataset's own."""
    from ..data import CostateDataset
    from ..exceptions import DatasetMismatchError
    from ..problem import ControlAffineProblem

    if not isinstance(dataset, CostateDataset):
        raise TypeError(f"dataset: expected a CostateDataset (from generate_dataset or CostateDataset.load), got "
                        f"{type(dataset).__name__}")
    if problem is None:
        problem = dataset.problem
    if problem is None:
        raise ValueError(
            f"problem: the dataset (problem {dataset.problem_name!r}) stores no problem (it was saved by an older "
            "octoolbox); pass the problem it was generated for, train_conn(dataset, problem=...)"
        )
    if not isinstance(problem, ControlAffineProblem):
        raise TypeError(f"problem: expected a ControlAffineProblem or None, got {type(problem).__name__}")
    if not problem.matches(dataset.fingerprint):
        raise DatasetMismatchError(
            f"problem: the dataset was generated for fingerprint {dataset.fingerprint[:12]} ({dataset.problem_name!r}), "
            f"but problem {problem.name!r} has fingerprint {problem.unbounded_fingerprint[:12]} (without bounds); "
            "pass the dataset's own problem, or leave problem out"
        )
    return problem


#: :func:`winsorised_rms` caps the window norms at this multiple of their 99th percentile.
TAIL_FACTOR = 10.0


def winsorised_rms(rows: np.ndarray, factor: float = TAIL_FACTOR) -> float:
    """The per-entry RMS of ``rows`` (shape (W, nx)) with each row's norm capped at ``factor``
    times the 99th percentile of the norms (a row above it is scaled down to it); 1.0 for
    all-zero rows. The plain RMS on the data of the library's studies, except a heavy tail:
    on cart-pole's bounded data (co-states up to 4e6 near the edge of the feasible set, 99 %
    of the windows below 16) the plain RMS is 1.5e4."""
    rows = np.asarray(rows, dtype=float)
    norms = np.linalg.norm(rows, axis=1)
    if norms.size == 0:
        return 1.0
    cap = factor * float(np.percentile(norms, 99.0))
    shrink = np.ones_like(norms)
    above = norms > cap
    shrink[above] = cap / norms[above]
    return float(np.sqrt(np.mean((rows * shrink[:, None]) ** 2))) or 1.0


def _sampled_lqr_gains(problem, n: int, substeps: int) -> np.ndarray:
    """The LQR prior of a sampled CoNN: the discrete LQR of the sampled problem at the target
    (:meth:`~octoolbox.sampled_pmp.SampledConditions.linearisation`, the stage cost's cross
    term included), ``p_{k+1+j} = P A_cl^{j+1} (x_k - x_t)``: the windows' alignment."""
    from ..sampled_pmp import discrete_lqr, sampled_conditions

    P, K = discrete_lqr(problem, substeps=substeps)
    A, B = sampled_conditions(problem, substeps=substeps).linearisation()[:2]
    A_cl = A - B @ K
    return _powers(P @ A_cl, A_cl, n)


def _powers(first: np.ndarray, step: np.ndarray, n: int) -> np.ndarray:
    """``first @ step^j`` for ``j = 0 .. n - 1``, shape (n, nx, nx): the gains of the ``n``
    predicted co-states along the LQR closed loop."""
    gains = np.empty((n,) + first.shape)
    M = first
    for j in range(n):
        gains[j] = M
        M = M @ step
    return gains


def _lqr_gains(problem, n: int) -> np.ndarray:
    gain = lqr(problem)
    return _powers(np.array(gain.P, dtype=float), scipy.linalg.expm(gain.A_cl * problem.dt), n)


def train_conn(
    dataset,
    *,
    horizon: int = 11,
    continuity_weight: float = 0.0,
    problem=None,
    hidden=(64, 64),
    activation: str = "softplus",
    lqr_prior: bool = True,
    extrapolation: str = "hold",
    epochs: int = 300,
    batch_size: int | None = None,
    lr: float | None = None,
    warmup: float = 0.0,
    dtype: str = "float32",
    continuity_samples: int | None = None,
    continuity_scheme: str = "cubic",
    descent_weight: float = 0.0,
    descent_margin: float = 0.5,
    descent_states: int = 1024,
    saturation_weight: float = 0.0,
    lbfgs_steps: int = 200,
    lbfgs_windows: int = 16384,
    validation_fraction: float = 0.1,
    patience: int = 60,
    min_delta: float = 1e-3,
    floor: float = 1e-2,
    seed: int = 0,
    device: str | torch.device = "cpu",
    num_threads: int | None = 1,
    progress: bool = True,
) -> CoNN:
    """Train a CoNN on the sliding windows of ``dataset``.

    Adam on large mini-batches (in ``dtype``) with a linear warm-up and cosine decay, the best
    validation checkpoint kept and early stopping on a validation loss that stopped
    improving by ``min_delta``, then an optional L-BFGS polish in float64 on a fixed subset
    of the training windows, kept only if it improves the validation loss. The model
    returned is float64 whatever ``dtype``.

    Parameters
    ----------
    dataset : CostateDataset
        Optimal trajectories on the uniform grid (see :func:`~octoolbox.generate_dataset`).
    horizon : int
        ``n``, the number of co-states predicted (the paper: 11).
    continuity_weight : float
        Weight of the continuity loss (0 for the paper's plain CoNN). On sampled data
        (``dataset.sampled``) it is the discrete co-state recursion at the data's states and
        inputs (:mod:`octoolbox.network.loss`); ``continuity_scheme`` does not apply there.
    problem : ControlAffineProblem, optional
        The problem the model is for; default ``dataset.problem``, the one the data were
        generated for; it must match the dataset (:meth:`ControlAffineProblem.matches`). It
        is stored in the model as given (bounds included: ``conn.problem``). On the paper's
        (unconstrained) data the continuity loss uses the unbounded problem's co-state ODE
        and the model serves any bounds; on constrained data (``dataset.constrained``) it
        uses the bounded problem's smoothed saturated ODE at the last eps the data were
        solved with, and the model serves exactly those bounds. On sampled data
        (``dataset.sampled``, from ``generate_dataset(..., sampled=True)``) the model predicts
        the next ``n`` *discrete* co-states ``p_{k+1..k+n}`` from ``x_k`` (see
        :func:`~octoolbox.sliding_windows`), its LQR prior is the sampled problem's discrete
        LQR, and ``meta["sampled"]`` (``dt``, ``substeps``) tells
        :class:`~octoolbox.CoNNController` to solve the sampled box QP
        (:mod:`octoolbox.sampled_pmp`).
    hidden, activation, lqr_prior, extrapolation
        Network shape and behaviour outside the training states' box, see :class:`CoNN`.
    epochs, batch_size, lr
        Adam settings: at most ``epochs`` passes over the training windows in batches of
        ``batch_size``, the learning rate rising linearly to ``lr`` over the first
        ``warmup`` fraction of the steps, then decaying as a cosine to ``lr / 100``.
        Default ``batch_size``: a 64th of the training windows, within [256, 4096] (large
        batches keep the arithmetic ahead of torch's per-operation cost; at least 64 steps
        per epoch keep small datasets learning); default ``lr``: ``3e-3 sqrt(batch_size / 256)``
        (Adam's square-root scaling with the batch).
    warmup : float
        Fraction of the Adam steps spent warming up, in [0, 0.5].
    dtype : {"float32", "float64"}
        Precision of the Adam phase (float32 halves the arithmetic; the polish and the
        returned model are float64).
    continuity_samples : int or None
        Steps of each window that a training batch's continuity term integrates (drawn at
        random per batch; an unbiased estimate of the mean over all ``n - 1``); None uses all.
        Validation always uses all. It saves time with the step schemes (``"rk4"``,
        ``"hermite-simpson"``) only: the quadratures evaluate the ODE at every node anyway.
    continuity_scheme : {"cubic", "hermite-simpson", "rk4", "trapezoid"}
        The step defect of the continuity loss (see :mod:`octoolbox.network.loss`): against
        the integral of the cubic through the ODE's derivatives at the four nearest nodes
        (fourth order, one ODE evaluation per node for the whole window, the default),
        Hermite-Simpson collocation (fourth order, three evaluations per step), one RK4 step
        from each node (fourth order, four evaluations per step in sequence, the earlier
        releases' loss) or the trapezoidal rule (second order, one evaluation per node).
    descent_weight, descent_margin, descent_states
        Weight of the descent condition (:mod:`octoolbox.network.descent`; 0, the default, leaves
        it out): the predicted co-state's own closed loop must descend its value by at least
        ``descent_margin`` (in (0, 1)) times the running cost, at each batch's window inputs and at
        ``descent_states`` fixed states drawn uniformly in the box of the training trajectories'
        initial states. It removes the false equilibria a sharp fit leaves (van der Pol's
        bounded CoNN with 2000 L-BFGS steps: ``BENCHMARKS.md``); on cart-pole's bounded data it
        lowered the reach in two of three seeds, so measure it on your problem before relying
        on it. Continuous data only, with a diagonal ``R`` where the data are constrained.
    saturation_weight : float
        Weight of the saturation condition (:mod:`octoolbox.network.saturation`; 0, the default,
        leaves it out): where the data's input lies on a bound, the first predicted co-state must
        reach beyond the saturation edge, so that the box QP gives that input too (one-sided: a
        co-state further beyond costs nothing), measured in input units. On a torque-limited
        pendulum whose optimum catches poles the default fit lets fall, weight 1 took the p95 gap
        from +3777 % to +12.6 % (``BENCHMARKS.md``). Constrained data only
        (``dataset.constrained``), continuous or sampled.
    lbfgs_steps : int
        L-BFGS iterations after Adam (0 to skip).
    lbfgs_windows : int
        Training windows (a fixed random subset) in the L-BFGS batch; bounds its memory.
    validation_fraction : float
        Fraction of *trajectories* held out for validation and checkpoint selection.
    patience : int
        Early stopping: epochs without a validation loss below ``(1 - min_delta)`` times the
        best so far.
    min_delta : float
        Relative improvement that counts as progress for early stopping.
    floor : float
        Loss-scale floors relative to the data's RMS co-state and state deviation (each
        :func:`winsorised_rms`: a few trajectories near the edge of a bounded problem's
        feasible set carry co-states 1e4 times the others' and would otherwise set the floor
        of every window, so that the loss ignored all but them).
    seed : int
        Seeds the split, the initialisation, the batch order and the sampled steps.
    device : str or torch.device
        ``"cpu"`` (default) or e.g. ``"cuda"``.
    num_threads : int or None
        torch CPU threads during training (restored afterwards); None leaves torch's
        setting alone.
    progress : bool
        Show a progress bar.

    Returns
    -------
    CoNN
        In eval mode, float64, with ``meta["history"]`` (per-epoch losses, seconds) and the
        training settings and throughput in ``meta["training"]``.

    Raises
    ------
    TypeError
        ``dataset`` is not a CostateDataset, or ``problem`` is not a ControlAffineProblem.
    ValueError
        The dataset stores no problem and none is given; a bad ``dtype``, ``warmup``,
        ``batch_size``, ``continuity_samples`` or ``continuity_scheme``.
    DatasetMismatchError
        ``problem`` is not the dataset's (a :class:`~octoolbox.ModelMismatchError`).
    """
    settings = {k: v for k, v in locals().items() if k not in ("dataset", "problem", "progress")}
    dtypes = {"float32": torch.float32, "float64": torch.float64}
    if dtype not in dtypes:
        raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
    if not 0.0 <= float(warmup) <= 0.5:
        raise ValueError(f"warmup: expected a fraction in [0, 0.5], got {warmup!r}")
    for arg, value in (("batch_size", 256 if batch_size is None else batch_size), ("lbfgs_windows", lbfgs_windows)):
        if not is_integer(value) or value < 1:
            raise ValueError(f"{arg}: expected a positive integer, got {value!r}")
    if continuity_samples is not None and (isinstance(continuity_samples, bool) or int(continuity_samples) < 1):
        raise ValueError(f"continuity_samples: expected a positive integer or None, got {continuity_samples!r}")
    if not is_number(descent_weight) or not np.isfinite(descent_weight) or descent_weight < 0:
        raise ValueError(f"descent_weight: expected a finite number >= 0, got {descent_weight!r}")
    if not is_number(descent_margin) or not 0.0 < descent_margin < 1.0:
        raise ValueError(f"descent_margin: expected a number in (0, 1), got {descent_margin!r}")
    if not is_integer(descent_states) or descent_states < 0:
        raise ValueError(f"descent_states: expected an integer >= 0, got {descent_states!r}")
    if not is_number(saturation_weight) or not np.isfinite(saturation_weight) or saturation_weight < 0:
        raise ValueError(f"saturation_weight: expected a finite number >= 0, got {saturation_weight!r}")
    if continuity_scheme not in SCHEMES:
        raise ValueError(f"continuity_scheme: expected one of {', '.join(map(repr, SCHEMES))}, got "
                         f"{continuity_scheme!r}")
    with torch_threads(num_threads):
        return _train(dataset, problem, settings, dtypes[dtype], progress)


@contextlib.contextmanager
def torch_threads(num_threads: int | None):
    """torch's CPU threads set to ``num_threads`` inside the block (None: left alone) and
    restored after it, however it ends."""
    previous = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _train(dataset, problem, cfg: dict, adam_dtype: torch.dtype, progress: bool) -> CoNN:
    from ..data.windows import sliding_windows, split_trajectories

    source = _resolve_problem(dataset, problem)
    recursion = bool(dataset.sampled) and cfg["continuity_weight"] > 0  # the discrete co-state recursion
    if dataset.constrained:  # the bounded TPBVP's data: its smoothed saturated canonical ODE
        problem = source
        if not problem.R_is_diagonal and cfg["continuity_weight"] > 0 and not dataset.sampled:
            raise UnsupportedProblemError(
                f"continuity_weight: the constrained data of {problem.name!r} come from the box-QP law of a "
                "non-diagonal R, an implicit function that the continuity loss cannot integrate in torch; "
                f"train with continuity_weight=0 on this dataset, got {cfg['continuity_weight']}"
            )
        eps = float((dataset.metadata.get("solver_options") or {}).get("eps_schedule", [None])[-1] or EPS_SCHEDULE[-1])
        y = ca.SX.sym("y", 2 * problem.nx)
        ode = ca.Function("ode_constrained", [y], [problem.pmp.ode_smooth(y, eps)])
    else:  # the paper's: the unconstrained TPBVP's data and ODE
        problem = source.unbounded() if source.is_bounded else source
        ode = problem.pmp.ode
    n, device, seed = int(cfg["horizon"]), cfg["device"], cfg["seed"]
    # The windows of the training and of the validation trajectories, each cut once straight from
    # the trajectories (ordered by trajectory, then start), never as masked copies of all windows:
    # on attitude's 2304 trajectories of 601 points those copies cost about 20 s and 3.4 GB per training.
    train_traj, val_traj = split_trajectories(dataset, validation=cfg["validation_fraction"], seed=seed)
    parts = [sliding_windows(dataset, n, trajectories=np.sort(t)) for t in (train_traj, val_traj)]
    train_in = parts[0].x_in
    seen = np.concatenate([p.x_in for p in parts])  # the box of every window's input

    dx = train_in - problem.x_target
    lam0 = parts[0].lam_target[:, 0]
    x_std = train_in.std(axis=0)
    x_std = np.where(x_std > 1e-12, x_std, 1.0)
    rms_dx, rms_lam = winsorised_rms(dx), winsorised_rms(lam0)
    del dx, lam0
    torch.manual_seed(seed)
    gains = _sampled_lqr_gains(problem, n, dataset.substeps) if dataset.sampled else _lqr_gains(problem, n)
    model = CoNN(
        problem.nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=gains,
        x_mean=train_in.mean(axis=0), x_std=x_std, out_scale=rms_lam / rms_dx,
        hidden=cfg["hidden"], activation=cfg["activation"], lqr_prior=cfg["lqr_prior"], x_low=seen.min(axis=0),
        x_high=seen.max(axis=0), extrapolation=cfg["extrapolation"], problem=source,
        fingerprint=dataset.fingerprint,
    ).to(device)
    names = ("x_window", "lam_target")  # the network input is x_window[:, 0]
    host = {k: tuple(getattr(p, k) for p in parts) for k in names}  # read-only: only ever read
    if recursion:
        coefficients = _recursion_nodes(dataset, problem)
        a, Bm = zip(*(_recursion_windows(coefficients, dataset, p) for p in parts))
        host["a"], host["Bm"] = a, Bm
    saturation = cfg["saturation_weight"] > 0
    if saturation:
        if not dataset.constrained:
            raise ValueError(
                f"saturation_weight: the saturation condition learns where the bounds are active, and this dataset of "
                f"{problem.name!r} holds the paper's unconstrained data (no bound is active in it); generate it with "
                f"generate_dataset(..., constrained=True), or train with saturation_weight=0, got "
                f"{cfg['saturation_weight']}")
        from .saturation import saturation_conditions

        sampled = (dataset.dt, dataset.substeps) if dataset.sampled else None
        conditions = [saturation_conditions(problem, p.x_in, p.lam_target[:, 0], sampled) for p in parts]
        for i, key in enumerate(("c", "G", "scale", "side")):
            host[key] = tuple(part[i] for part in conditions)
        del conditions
    del parts, seen
    descent = _descent_term(dataset, problem, train_traj, cfg) if cfg["descent_weight"] > 0 else None
    loss_fn = _Loss(None if recursion else ode, model, n, problem.dt, cfg["continuity_weight"], cfg["floor"] * rms_lam,
                    cfg["floor"] * rms_dx, scheme="recursion" if recursion else cfg["continuity_scheme"],
                    descent=descent, saturation_weight=cfg["saturation_weight"])

    def tensors(part: int, dtype, rows=None):
        """``[x_window, lam_target, weights]`` of the training (0) or validation (1) windows,
        component-major (``(nx, n, W)``, ``(nx, n, W)``, ``(2 nx, W)``: the loss's layout), the
        loss's per-window weights computed once, in float64; on sampled data with the
        continuity term also the recursion's ``a`` (nx, n - 1, W) and ``Bm`` (nx, nx, n - 1, W); with the
        saturation condition its ``c``, ``scale``, ``side`` (nu, W) and ``G`` (nx, nu, W)."""
        pick = (lambda k: host[k][part]) if rows is None else (lambda k: host[k][part][rows])
        with warnings.catch_warnings():  # the windows are read-only arrays; these tensors are never written
            warnings.filterwarnings("ignore", "The given NumPy array is not writable", UserWarning)
            xw, lam = (torch.as_tensor(pick(k), dtype=torch.float64, device=device) for k in names)
        w = loss_fn.weights(lam, xw)
        out = [xw.permute(2, 1, 0), lam.permute(2, 1, 0), w]
        if recursion:
            out += [torch.as_tensor(pick("a"), device=device).permute(2, 1, 0),
                    torch.as_tensor(pick("Bm"), device=device).permute(2, 3, 1, 0)]
        if saturation:
            c, G, scale, side = (torch.as_tensor(pick(k), dtype=torch.float64, device=device)
                                 for k in ("c", "G", "scale", "side"))
            out += [c.T, G.permute(1, 2, 0), scale.T, side.T]
        return [t.to(dtype).contiguous() for t in out]

    def loss_on(data, **options):
        xw, lam, w = data[:3]
        split = 5 if recursion else 3  # then the recursion's two coefficients, then the saturation conditions
        coefficients, conditions = data[3:split], data[split:]
        return loss_fn.components(model, xw[:, 0].T, lam, xw, w, coefficients=coefficients or None,
                                  saturation=conditions or None, **options)

    table, val = _Table(tensors(0, adam_dtype)), tensors(1, adam_dtype)
    train = table.parts()
    num, has_val = table.windows, val[0].shape[-1] > 0
    # what the polish reads, taken now: Adam then runs without the float64 training windows
    val64 = tensors(1, torch.float64)
    polish = None
    if cfg["lbfgs_steps"] > 0:
        rows = np.random.default_rng(seed).permutation(num)[: cfg["lbfgs_windows"]]
        polish = tensors(0, torch.float64, np.sort(rows))
    for k in host:
        host[k] = (None, host[k][1])
    generator = torch.Generator(device="cpu").manual_seed(seed)

    def evaluate(data, batch=16384):
        with torch.inference_mode():  # in blocks: bounded memory for any dataset size
            sums, count = np.zeros(3), 0
            for i in range(0, data[0].shape[-1], batch):
                part = [t[..., i : i + batch] for t in data]
                sums += part[0].shape[-1] * np.array([float(v) for v in loss_on(part)])
                count += part[0].shape[-1]
            return list(sums / max(count, 1))

    exact = {name: b.detach().clone() for name, b in model.named_buffers()}  # float64 structure, restored below
    model.to(adam_dtype)
    batch_size = int(np.clip(num // 64, 256, 4096)) if cfg["batch_size"] is None else int(cfg["batch_size"])
    batch_size = min(batch_size, num)
    lr = 3e-3 * math.sqrt(batch_size / 256) if cfg["lr"] is None else float(cfg["lr"])
    cfg = {**cfg, "batch_size_used": batch_size, "lr_used": lr}
    steps_per_epoch = math.ceil(num / batch_size)
    total = max(1, cfg["epochs"] * steps_per_epoch)
    warm = max(1, int(cfg["warmup"] * total)) if cfg["warmup"] > 0 else 0
    optimizer = _Adam(list(model.parameters()), lr)

    def rate(step: int) -> float:  # multiplier of lr: linear warm-up, then cosine to 1/100
        if step < warm:
            return (step + 1) / warm
        progress_ = (step - warm) / max(1, total - warm)
        return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress_)))

    history = {"epoch": [], "train": [], "val": [], "prediction": [], "continuity": [], "time": []}
    best = (float("inf"), copy.deepcopy(model.state_dict()))
    since_best, windows_seen, step = 0, 0, 0
    start = time.perf_counter()
    from tqdm.auto import tqdm

    bar = tqdm(range(cfg["epochs"]), desc=f"train CoNN ({problem.name})", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        perm = torch.randperm(num, generator=generator).to(device)
        shuffled = table.gathered(perm)  # one gather per epoch: each batch a slice
        running = []  # the batches' (total, prediction, continuity), summed once at the epoch's end
        for i in range(0, num, batch_size):
            part = [t[..., i : i + batch_size] for t in shuffled]
            optimizer.lr = lr * rate(step)
            optimizer.zero_grad()
            loss, pred_part, cont_part = loss_on(part, samples=cfg["continuity_samples"], generator=generator)
            loss.backward()
            optimizer.step()
            step += 1
            running += (loss.detach(), pred_part, cont_part)
        windows_seen += num
        model.eval()
        sizes = torch.full((len(running) // 3,), float(batch_size), dtype=torch.float64, device=device)
        sizes[-1] = num - batch_size * (len(sizes) - 1)
        tr = (sizes @ torch.stack(running).view(-1, 3).double() / num).tolist()  # the epoch's mean batch loss
        va = evaluate(val) if has_val else evaluate(train)
        _record(history, epoch, tr, va, start)
        if va[0] < best[0] * (1.0 - cfg["min_delta"]):
            since_best = 0
        else:
            since_best += 1
        if va[0] < best[0]:
            best = (va[0], copy.deepcopy(model.state_dict()))
        bar.set_postfix(train=f"{tr[0]:.2e}", val=f"{va[0]:.2e}")
        if since_best >= cfg["patience"]:
            break
    bar.close()
    adam_wall = time.perf_counter() - start
    model.load_state_dict(best[1])
    model.to(torch.float64)
    with torch.no_grad():  # the LQR gains, scaling and box exactly as computed, not rounded through float32
        for name, buffer in model.named_buffers():
            buffer.copy_(exact[name])
    best = (evaluate(val64)[0] if has_val else best[0], best[1])

    if polish is not None:
        lbfgs = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=int(cfg["lbfgs_steps"]), history_size=50,
                                  line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure():
            lbfgs.zero_grad(set_to_none=True)
            loss, _, _ = loss_on(polish)
            loss.backward()
            return loss

        model.train()
        lbfgs.step(closure)
        model.eval()
        va = evaluate(val64) if has_val else evaluate(polish)
        if np.isfinite(va[0]) and va[0] < best[0]:
            best = (va[0], copy.deepcopy(model.state_dict()))
            _record(history, history["epoch"][-1] + 1 if history["epoch"] else 0, evaluate(polish), va, start,
                    tag="lbfgs")
        model.load_state_dict(best[1])
    model.eval()
    settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()}
    settings["device"] = str(settings["device"])
    if dataset.sampled:
        model.meta["sampled"] = {"dt": float(dataset.dt), "substeps": int(dataset.substeps)}
    model.meta.update({
        "history": history,
        "training": {
            **settings, "hidden": list(cfg["hidden"]), "epochs_run": len(history["epoch"]),
            "windows_train": int(num), "windows_val": int(val[0].shape[-1]), "best_val_loss": best[0],
            "adam_windows_per_s": windows_seen / adam_wall if adam_wall > 0 else float("nan"),
            "wall_time_s": time.perf_counter() - start,
        },
    })
    return model


def _descent_term(dataset, problem, train_traj, cfg: dict):
    """The :class:`~octoolbox.network.descent.DescentTerm` of ``train_conn``'s descent settings: its
    fixed states uniform in the box of the training trajectories' initial states, its floor
    ``floor^2`` times the RMS running cost at them (the data's law)."""
    from .descent import DescentTerm

    if dataset.sampled:
        raise UnsupportedProblemError(
            f"descent_weight: the descent condition is the continuous-time HJB's, and sampled data "
            f"({problem.name!r}, dt = {dataset.dt:g}) have discrete co-states; train with descent_weight=0 "
            f"on this dataset, got {cfg['descent_weight']}")
    if dataset.constrained and not problem.R_is_diagonal:
        raise UnsupportedProblemError(
            f"descent_weight: the constrained data of {problem.name!r} come from the box-QP law of a non-diagonal "
            f"R, an implicit function the descent term cannot evaluate in torch; train with descent_weight=0 "
            f"on this dataset, got {cfg['descent_weight']}")
    rows = np.sort(train_traj)
    x0, lam0 = dataset.x[rows, 0], dataset.lam[rows, 0]
    pmp = problem.pmp
    law = pmp.u_saturated if dataset.constrained else pmp.u_unconstrained
    u0 = np.array(law.map(len(x0))(x0.T, lam0.T)).reshape(problem.nu, -1)
    L0 = np.array(pmp.L.map(len(x0))(x0.T, u0)).ravel()
    floor = cfg["floor"] ** 2 * max(float(np.sqrt(np.mean(L0 ** 2))), 1e-300)
    states = np.random.default_rng(cfg["seed"]).uniform(x0.min(axis=0), x0.max(axis=0),
                                                        (int(cfg["descent_states"]), problem.nx))
    return DescentTerm(problem, states, weight=cfg["descent_weight"], margin=cfg["descent_margin"], floor=floor,
                       constrained=dataset.constrained)


def _recursion_nodes(dataset, problem) -> tuple[np.ndarray, np.ndarray]:
    """The discrete recursion's coefficients at every stored sample ``(x_k, u_k)``
    (:mod:`octoolbox.network.loss`): ``a`` (M (N - 1), nx), ``Bm`` (M (N - 1), nx, nx), at the
    data's states and inputs. The inputs are recovered from the stored ``(x_k, p_{k+1})`` as
    the argmin of the exact sampled box QP of ``problem`` (the data's RK4 steps, chord Newton
    run to convergence)."""
    from ..sampled_pmp import data_inputs
    from .loss import recursion_coefficients

    nx = dataset.x.shape[2]
    x = dataset.x[:, :-1].reshape(-1, nx)
    exact, u = data_inputs(problem, dataset.dt, dataset.substeps, x, dataset.lam[:, 1:].reshape(-1, nx),
                           "continuity_weight")
    return recursion_coefficients(exact, x, u)


def _recursion_windows(coefficients, dataset, windows) -> tuple[np.ndarray, np.ndarray]:
    """``(a, Bm)`` of :func:`_recursion_nodes` at every window's nodes ``1 .. n - 1``:
    (W, n - 1, nx) and (W, n - 1, nx, nx)."""
    a, Bm = coefficients
    N = dataset.x.shape[1]
    nodes = windows.traj_index[:, None] * (N - 1) + windows.k[:, None] + np.arange(1, windows.n)  # (W, n - 1)
    return a[nodes], Bm[nodes]


class _Adam:
    """Adam (torch's defaults: betas 0.9, 0.999, eps 1e-8, no weight decay) on ``params``, one
    learning rate ``lr`` (an attribute, set before each ``step``).

    Where torch has its fused kernel for the parameters' device and dtype
    (``torch._fused_adam_``, what ``torch.optim.Adam(fused=True)`` runs), the kernel is called
    directly, with one step counter for all parameters: the same arithmetic bit for bit
    (``tests/test_training_speed_paths.py``) without ``Adam.step``'s own work per call (grouping
    the tensors by device and dtype, a counter per parameter, profiling hooks), which cost more
    than the kernel at these sizes (van der Pol, 64x64: about 46 against 18 us a step).
    Elsewhere ``torch.optim.Adam``, fused where it can be."""

    def __init__(self, params: list, lr: float):
        self.params, self.lr = params, float(lr)
        self.fused = self._probe(params[0])
        if self.fused:
            self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
            self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
            self.counts = [0] * len(params)  # each parameter's Adam steps
            self.count = torch.zeros((), dtype=torch.float32, device=params[0].device)  # as fused Adam keeps it
            return
        try:
            self.optimizer = torch.optim.Adam(params, lr=lr, fused=True)
        except (RuntimeError, ValueError):  # a device without fused Adam
            self.optimizer = torch.optim.Adam(params, lr=lr)

    @staticmethod
    def _probe(p) -> bool:
        """Whether the fused kernel runs on tensors like ``p``."""
        kernel = getattr(torch, "_fused_adam_", None)
        if kernel is None:
            return False
        t = [torch.zeros(1, dtype=p.dtype, device=p.device) for _ in range(4)]
        try:
            kernel([t[0]], [t[1]], [t[2]], [t[3]], [], [torch.ones((), dtype=torch.float32, device=p.device)],
                   amsgrad=False, lr=1e-3, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8, maximize=False,
                   grad_scale=None, found_inf=None)
        except (RuntimeError, TypeError, NotImplementedError):
            return False
        return True

    def zero_grad(self):
        for p in self.params:
            p.grad = None

    def step(self):
        if not self.fused:
            for group in self.optimizer.param_groups:
                group["lr"] = self.lr
            self.optimizer.step()
            return
        grads = [p.grad for p in self.params]
        keep = [i for i, g in enumerate(grads) if g is not None]  # as torch's Adam: no gradient, no step
        for i in keep:
            self.counts[i] += 1
        if len(keep) == len(grads) and min(self.counts) == max(self.counts):  # training's case: one counter
            self.count.fill_(self.counts[0])
            steps, params, exp_avg, exp_avg_sq = [self.count] * len(grads), self.params, self.exp_avg, self.exp_avg_sq
        elif keep:
            grads, params, exp_avg, exp_avg_sq = ([v[i] for i in keep] for v in (grads, self.params, self.exp_avg,
                                                                                self.exp_avg_sq))
            steps = [torch.tensor(float(self.counts[i]), device=self.count.device) for i in keep]
        else:
            return
        torch._fused_adam_(params, grads, exp_avg, exp_avg_sq, [], steps, amsgrad=False, lr=self.lr, beta1=0.9,
                           beta2=0.999, weight_decay=0.0, eps=1e-8, maximize=False, grad_scale=None, found_inf=None)


class _Table:
    """Tensors of one set of windows (the last axis) as one 2-D table, a column per window, so
    that an epoch's shuffle is one ``index_select`` (a strided gather per tensor, or a gather of
    each batch, costs several times more)."""

    def __init__(self, parts: list[torch.Tensor]):
        self.shapes = [t.shape[:-1] for t in parts]
        self.windows = parts[0].shape[-1]
        self.table = torch.cat([t.reshape(-1, self.windows) for t in parts])

    def _split(self, table: torch.Tensor) -> list[torch.Tensor]:
        rows = [math.prod(shape) for shape in self.shapes]
        return [part.view(*shape, -1) for part, shape in zip(table.split(rows), self.shapes)]

    def parts(self) -> list[torch.Tensor]:
        """The tensors, views of the table."""
        return self._split(self.table)

    def gathered(self, order: torch.Tensor) -> list[torch.Tensor]:
        """The tensors with their windows in ``order`` (a permutation: each window once)."""
        return self._split(self.table.index_select(1, order))


def _record(history, epoch, tr, va, start, tag=None):
    history["epoch"].append(epoch)
    history["train"].append(tr[0])
    history["val"].append(va[0])
    history["prediction"].append(va[1])
    history["continuity"].append(va[2])
    history["time"].append(time.perf_counter() - start)
    if tag:
        history.setdefault("tags", {})[str(epoch)] = tag


def plot_history(model_or_history):
    """Loss curves (train, validation, and the validation loss's two terms); returns the figure."""
    import matplotlib.pyplot as plt

    history = model_or_history.meta["history"] if isinstance(model_or_history, CoNN) else model_or_history
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    ax.semilogy(history["epoch"], history["train"], label="train")
    ax.semilogy(history["epoch"], history["val"], label="validation")
    ax.semilogy(history["epoch"], history["prediction"], ":", label="validation: prediction")
    if any(c > 0 for c in history["continuity"]):
        ax.semilogy(history["epoch"], history["continuity"], ":", label="validation: continuity")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (scaled units)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return fig
