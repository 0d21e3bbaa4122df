"""How do I export the controller to C and call it?

The whole controller (network up to lam_hat[0], q(x, lam) and the exact box QP) becomes one
CasADi Function, CasADi generates its C code, the system compiler builds a shared library,
and ExportedController calls it from Python through ctypes (main.c in the same folder times
it from C). The exported function equals the Python controller to rounding.

Run: python examples/export_to_c.py [OUT_FOLDER]   (writes the C files to OUT_FOLDER/c)
"""

import sys
import time
from pathlib import Path

import numpy as np

import octoolbox as ot

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out/examples")
out.mkdir(parents=True, exist_ok=True)

problem = ot.load_problem("paper_1d").replace(u_min=-20.1, u_max=20.1)  # the paper's bounded case
data = ot.generate_dataset(problem, ot.uniform_grid(-5, 5, 51), progress=False)
conn = ot.train_conn(data, horizon=11, hidden=(16, 16), epochs=30, progress=False)

# One CasADi Function x -> u, its C code, a shared library, a timing harness (main.c) and a README.
files = ot.export_controller(conn, problem, "c", out / "c")
print("written:", ", ".join(f.name for f in files))
library = next(f for f in files if f.suffix == ".so")
exported = ot.ExportedController(library)  # the library, called through ctypes

python_controller = ot.CoNNController(conn, qp="clip")  # conn.problem: the bounded problem it was trained for
states = np.random.default_rng(0).uniform(-8, 8, size=(1000, 1))
diff = max(float(np.abs(exported(s) - python_controller(s)).max()) for s in states)
start = time.perf_counter()
for s in states:
    exported(s)
per_call = (time.perf_counter() - start) / len(states)
print(f"max |u_C - u_Python| over {len(states)} states: {diff:.1e}; {1e6 * per_call:.1f} us per call from Python")
assert diff <= 1e-9
