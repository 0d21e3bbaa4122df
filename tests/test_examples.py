"""Every script in examples/ runs headless, answers its question (each asserts its own
result) and writes its figure; the README links each one."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
FIGURES = {
    "declare_and_compare.py": "compare.png",
    "train_and_run.py": "closed_loop.png",
    "bounded_osqp.py": "bounded_inputs.png",
    "export_to_c.py": "c/README.md",
}


def test_there_are_at_least_four_examples_and_the_readme_links_them():
    assert len(EXAMPLES) >= 4
    readme = (ROOT / "README.md").read_text()
    for path in EXAMPLES:
        assert f"examples/{path.name}" in readme, f"README.md does not link examples/{path.name}"
        assert path.name in FIGURES, f"tests/test_examples.py: say which file examples/{path.name} writes"


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(path, tmp_path):
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    proc = subprocess.run([sys.executable, str(path), str(tmp_path)], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, f"{path.name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert (tmp_path / FIGURES[path.name]).is_file()
    assert proc.stdout.strip(), f"{path.name} printed nothing"
