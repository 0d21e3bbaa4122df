"""How do I train a CoNN on my own problem and see how close it gets to the optimal controller?

A Duffing oscillator declared in a problem file of one's own (examples/problems/duffing.py):
optimal trajectories from a grid of initial states,
a co-state network trained on them (the paper's prediction and continuity losses), and the
network's controller run in closed loop next to the expert (the TPBVP re-solved at every
sample) from states it was not trained on. The problem travels with the data and the model:
train_conn needs no problem argument, and a saved model knows its problem.

Run: python examples/train_and_run.py [OUT_FOLDER]   (writes closed_loop.png and duffing.pt)
"""

import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import octoolbox as ot

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")
out.mkdir(parents=True, exist_ok=True)

problem = ot.load_problem(Path(__file__).parent / "problems" / "duffing.py")  # a problem file of yours

# Training data: 9 x 9 initial states in [-1.5, 1.5]^2, solved in parallel.
low, high = [-1.5, -1.5], [1.5, 1.5]
data = ot.generate_dataset(problem, ot.box_grid(low, high, 9), progress=False)
print(data.summary())

# Train (the dataset carries its problem), save, and load back as a user would.
conn = ot.train_conn(data, horizon=11, continuity_weight=1.0, hidden=(32, 32), epochs=60, progress=False)
conn.save(out / "duffing.pt")
conn = ot.CoNN.load(out / "duffing.pt")

# Closed loops (6 s) from 6 states the network never saw, the CoNN against the expert.
tests = ot.box_random(low, high, 6, seed=3)
print(f"{'x0':>18} {'J CoNN':>10} {'J expert':>10} {'gap':>9} {'|x(T)|':>8}")
gaps = []
fig, (phase, inputs) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
for i, x0 in enumerate(tests):
    run = ot.simulate(problem, ot.CoNNController(conn, qp="clip"), x0, T=6.0)
    ref = ot.simulate(problem, ot.ExpertController(problem), x0, T=6.0)
    gaps.append((run.cost - ref.cost) / ref.cost)
    print(f"{np.array2string(x0, precision=3):>18} {run.cost:>10.5f} {ref.cost:>10.5f} {gaps[-1]:>+9.2e} {run.final_distance:>8.1e}")
    phase.plot(run.x[:, 0], run.x[:, 1], color=f"C{i}", label="CoNN" if i == 0 else None)
    phase.plot(ref.x[:, 0], ref.x[:, 1], "k:", label="expert" if i == 0 else None)
    inputs.step(run.t[:-1], run.u[:, 0], where="post", color=f"C{i}")
    inputs.step(ref.t[:-1], ref.u[:, 0], "k:", where="post")
phase.set(xlabel="x1", ylabel="x2", title="closed loops from unseen states")
inputs.set(xlabel="t [s]", ylabel="u", title="inputs (held over each 50 ms sample)")
phase.legend()
fig.savefig(out / "closed_loop.png", dpi=100)
print(f"median |gap| {np.median(np.abs(gaps)):.2e}, max |gap| {np.max(np.abs(gaps)):.2e}; figure: {out / 'closed_loop.png'}")
assert np.median(np.abs(gaps)) < 1e-2
