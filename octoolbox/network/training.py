r"""Training a :class:`~octoolbox.CoNN` on optimal trajectories.

Loss, per window (paper eqs. L_prediction and L_continuity), in *scaled* units:

* prediction: :math:`\frac1n \sum_j \|(\hat\lambda_j - \lambda_j)/s_\lambda\|^2`;
* continuity: integrate :math:`(x_j, \hat\lambda_j)` of the data's state window and the
  prediction one step ``dt`` forward with RK4 on the problem's state/co-state ODE
  (compiled from CasADi to torch, so it works for any problem) and compare with
  :math:`(x_{j+1}, \hat\lambda_{j+1})`, :math:`j = 0..n-2`, scaled by :math:`s_x, s_\lambda`.

The scales are per window, :math:`s_\lambda = \mathrm{rms}_j\|\lambda_j\| + f_\lambda` (and
the same for :math:`x - x_t`), with floors :math:`f` at ``floor`` times the data's RMS: the
co-state spans orders of magnitude, and a raw MSE would fit the largest co-states only.
The total loss is ``prediction + continuity_weight * continuity``.

Optimisation: Adam on mini-batches with cosine learning-rate decay, the best validation
checkpoint kept, early stopping, then an optional full-batch L-BFGS polish that is kept only
if it improves the validation loss. Validation windows come from held-out trajectories.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import scipy.linalg
import torch

from ..lqr import lqr
from .casadi_torch import casadi_to_torch, rk4_step
from .conn import CoNN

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
    if dataset.fingerprint != problem.unbounded_fingerprint:
        raise DatasetMismatchError(
            f"problem: the dataset was generated for fingerprint {dataset.fingerprint[:12]} ({dataset.problem_name!r}), "
            f"but problem {problem.name!r} has fingerprint {problem.unbounded_fingerprint[:12]} (without bounds); "
            "pass the dataset's own problem, or leave problem out"
        )
    return problem


def _lqr_gains(problem, n: int) -> np.ndarray:
    gain = lqr(problem)
    step = scipy.linalg.expm(gain.A_cl * problem.dt)
    P = np.empty((n, problem.nx, problem.nx))
    M = gain.P.copy()
    for j in range(n):
        P[j] = M
        M = M @ step
    return P


class _Loss:
    def __init__(self, problem, model: CoNN, n: int, continuity_weight: float, lam_floor: float, x_floor: float):
        self.weight = float(continuity_weight)
        self.n, self.nx, self.dt = n, problem.nx, problem.dt
        self.lam_floor, self.x_floor = lam_floor, x_floor
        self.x_target = model.x_target
        if self.weight > 0:
            ode = casadi_to_torch(problem.pmp.ode)
            self.ode = lambda y: ode(y)[0]

    def __call__(self, model, x_in, lam_target, x_window):
        pred = model(x_in)
        s_lam = lam_target.square().sum(-1).mean(-1).sqrt() + self.lam_floor
        pred_loss = ((pred - lam_target) / s_lam[:, None, None]).square().mean()
        if self.weight <= 0:
            return pred_loss, pred_loss.detach(), torch.zeros((), dtype=pred.dtype)
        B, n, nx = pred.shape
        y = torch.cat([x_window[:, :-1], pred[:, :-1]], dim=-1).reshape(-1, 2 * nx)
        y_next = rk4_step(self.ode, y, self.dt).reshape(B, n - 1, 2 * nx)
        s_x = (x_window - self.x_target).square().sum(-1).mean(-1).sqrt() + self.x_floor
        cont = (((y_next[..., :nx] - x_window[:, 1:]) / s_x[:, None, None]).square().sum(-1)
                + ((y_next[..., nx:] - pred[:, 1:]) / s_lam[:, None, None]).square().sum(-1)).mean() / nx
        return pred_loss + self.weight * cont, pred_loss.detach(), cont.detach()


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
    batch_size: int = 256,
    lr: float = 3e-3,
    lbfgs_steps: int = 200,
    validation_fraction: float = 0.1,
    patience: int = 100,
    floor: float = 1e-2,
    seed: int = 0,
    device: str | torch.device = "cpu",
    num_threads: int | None = 1,
    progress: bool = True,
) -> CoNN:
    """Train a CoNN on the sliding windows of ``dataset``.

    Parameters
    ----------
    dataset : CostateDataset
        Optimal trajectories on the uniform grid (see :func:`~octoolbox.generate_dataset`).
    horizon : int
        ``n``, the number of co-states predicted (the paper: 11).
    continuity_weight : float
        Weight of the continuity loss (0 for the paper's plain CoNN).
    problem : ControlAffineProblem, optional
        The problem the model is for; default ``dataset.problem``, the one the data were
        generated for. Its fingerprint without bounds must match the dataset's. It is stored
        in the model as given (bounds included: ``conn.problem``); training itself uses the
        unbounded problem's co-state ODE.
    hidden, activation, lqr_prior, extrapolation
        Network shape and behaviour outside the training states' box, see :class:`CoNN`.
    epochs, batch_size, lr
        Adam settings (cosine decay from ``lr`` to ``lr / 100``).
    lbfgs_steps : int
        Full-batch L-BFGS iterations after Adam (0 to skip).
    validation_fraction : float
        Fraction of *trajectories* held out for validation and checkpoint selection.
    patience : int
        Early stopping: epochs without a better validation loss.
    floor : float
        Loss-scale floors relative to the data's RMS co-state and state deviation.
    seed : int
        Seeds the split, the initialisation and the batch order.
    device : str or torch.device
        ``"cpu"`` (default) or e.g. ``"cuda"``.
    num_threads : int or None
        torch CPU threads during training (restored afterwards). The default 1 is fastest
        for CoNN-sized networks, whose layers are too small to gain from threading; None
        leaves torch's setting alone.
    progress : bool
        Show a progress bar.

    Returns
    -------
    CoNN
        In eval mode, with ``meta["history"]`` (per-epoch losses) and the training settings.

    Raises
    ------
    TypeError
        ``dataset`` is not a CostateDataset, or ``problem`` is not a ControlAffineProblem.
    ValueError
        The dataset stores no problem and none is given.
    DatasetMismatchError
        ``problem`` is not the dataset's (a :class:`~octoolbox.ModelMismatchError`).
    """
    previous_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    try:
        return _train(dataset, horizon, continuity_weight, problem, hidden, activation, lqr_prior, extrapolation, epochs,
                      batch_size, lr, lbfgs_steps, validation_fraction, patience, floor, seed, device, progress)
    finally:
        torch.set_num_threads(previous_threads)


def _train(dataset, horizon, continuity_weight, problem, hidden, activation, lqr_prior, extrapolation, epochs, batch_size, lr,
           lbfgs_steps, validation_fraction, patience, floor, seed, device, progress) -> CoNN:
    from ..data.windows import sliding_windows, split_trajectories

    source = _resolve_problem(dataset, problem)
    problem = source.unbounded() if source.is_bounded else source
    n = int(horizon)
    windows = sliding_windows(dataset, n)
    train_traj, val_traj = split_trajectories(dataset, validation=validation_fraction, seed=seed)
    train_mask = np.isin(windows.traj_index, train_traj)
    val_mask = np.isin(windows.traj_index, val_traj)

    dx = windows.x_in[train_mask] - problem.x_target
    lam0 = windows.lam_target[train_mask][:, 0]
    x_std = windows.x_in[train_mask].std(axis=0)
    x_std = np.where(x_std > 1e-12, x_std, 1.0)
    rms_dx = float(np.sqrt(np.mean(dx**2))) or 1.0
    rms_lam = float(np.sqrt(np.mean(lam0**2))) or 1.0
    torch.manual_seed(seed)
    model = CoNN(
        problem.nx, n, dt=problem.dt, x_target=problem.x_target, P_lqr=_lqr_gains(problem, n),
        x_mean=windows.x_in[train_mask].mean(axis=0), x_std=x_std, out_scale=rms_lam / rms_dx,
        hidden=hidden, activation=activation, lqr_prior=lqr_prior, x_low=windows.x_in.min(axis=0),
        x_high=windows.x_in.max(axis=0), extrapolation=extrapolation, problem=source,
    ).to(device)
    as_t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64, device=device)  # noqa: E731
    tensors = {name: (as_t(getattr(windows, name)[train_mask]), as_t(getattr(windows, name)[val_mask]))
               for name in ("x_in", "lam_target", "x_window")}
    loss_fn = _Loss(problem, model, n, continuity_weight, floor * rms_lam, floor * rms_dx)
    train = [tensors[k][0] for k in ("x_in", "lam_target", "x_window")]
    val = [tensors[k][1] for k in ("x_in", "lam_target", "x_window")]
    has_val = val[0].shape[0] > 0

    def evaluate(data):
        with torch.no_grad():
            return [float(v) for v in loss_fn(model, *data)]

    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(1, epochs), eta_min=lr / 100)
    generator = torch.Generator(device="cpu").manual_seed(seed)
    history = {"epoch": [], "train": [], "val": [], "prediction": [], "continuity": [], "time": []}
    best = (float("inf"), copy.deepcopy(model.state_dict()))
    since_best = 0
    start = time.perf_counter()
    num = train[0].shape[0]
    from tqdm.auto import tqdm

    bar = tqdm(range(epochs), desc=f"train CoNN ({problem.name})", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        perm = torch.randperm(num, generator=generator).to(device)
        for i in range(0, num, batch_size):
            idx = perm[i : i + batch_size]
            optimizer.zero_grad(set_to_none=True)
            loss, _, _ = loss_fn(model, *(t[idx] for t in train))
            loss.backward()
            optimizer.step()
        scheduler.step()
        model.eval()
        tr = evaluate(train)
        va = evaluate(val) if has_val else tr
        _record(history, epoch, tr, va, start)
        if va[0] < best[0]:
            best, since_best = (va[0], copy.deepcopy(model.state_dict())), 0
        else:
            since_best += 1
        bar.set_postfix(train=f"{tr[0]:.2e}", val=f"{va[0]:.2e}")
        if since_best >= patience:
            break
    bar.close()
    model.load_state_dict(best[1])

    if lbfgs_steps > 0:
        lbfgs = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=int(lbfgs_steps), history_size=50,
                                  line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-14)

        def closure():
            lbfgs.zero_grad(set_to_none=True)
            loss, _, _ = loss_fn(model, *train)
            loss.backward()
            return loss

        model.train()
        lbfgs.step(closure)
        model.eval()
        tr = evaluate(train)
        va = evaluate(val) if has_val else tr
        if np.isfinite(va[0]) and va[0] < best[0]:
            best = (va[0], copy.deepcopy(model.state_dict()))
            _record(history, history["epoch"][-1] + 1 if history["epoch"] else 0, tr, va, start, tag="lbfgs")
        model.load_state_dict(best[1])
    model.eval()
    model.meta.update({
        "history": history,
        "training": {
            "horizon": n, "continuity_weight": float(continuity_weight), "hidden": list(hidden), "activation": activation,
            "lqr_prior": lqr_prior, "extrapolation": extrapolation, "epochs": epochs, "batch_size": batch_size, "lr": lr, "lbfgs_steps": lbfgs_steps,
            "validation_fraction": validation_fraction, "floor": floor, "seed": seed, "device": str(device),
            "windows_train": int(num), "windows_val": int(val[0].shape[0]), "best_val_loss": best[0],
            "wall_time_s": time.perf_counter() - start,
        },
    })
    return model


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
