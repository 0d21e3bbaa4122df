"""The API reference (docs/api, Sphinx + numpydoc) builds without a warning and covers the
whole public surface of the package."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import pytest

pytest.importorskip("sphinx")
pytest.importorskip("numpydoc")

import octoolbox  # noqa: E402

DOCS = Path(__file__).resolve().parent.parent / "docs" / "api"


def public_names() -> list[str]:
    """``dir(octoolbox)`` without private names and submodules."""
    return [
        name for name in dir(octoolbox)
        if not name.startswith("_") and not isinstance(getattr(octoolbox, name), types.ModuleType)
    ]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    # In a process of its own: autodoc (autodoc_preserve_defaults) rewrites the default values
    # of the functions it documents in the process that imports them.
    out = tmp_path_factory.mktemp("api")
    html, log = out / "html", out / "warnings.txt"
    proc = subprocess.run([sys.executable, "-W", "always", "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-q",
                           "-w", str(log), str(DOCS), str(html)], capture_output=True, text=True, timeout=600)
    # numpydoc reports docstrings it cannot parse (bad underline, unknown section) as Python
    # warnings, which Sphinx's -W does not turn into errors.
    parse = [line for line in proc.stderr.splitlines() if "Warning" in line and "Deprecation" not in line
             and any(part in line for part in ("numpydoc", "sphinx", "docutils"))]
    return proc.returncode, log.read_text() if log.exists() else "", parse, html


def test_builds_without_warnings(built):
    rc, log, parse, _ = built
    assert log.strip() == "", "Sphinx warnings:\n" + log
    assert not parse, "docstring warnings:\n" + "\n".join(parse)
    assert rc == 0


def test_every_public_name_is_documented(built):
    *_, html = built
    pages = "\n".join(p.read_text(encoding="utf-8") for p in html.glob("*.html"))
    missing = [name for name in public_names() if f'id="octoolbox.{name}"' not in pages]
    assert not missing, f"public names without an entry in docs/api: {missing}"


def test_every_exception_is_documented(built):
    *_, html = built
    import octoolbox.exceptions as exc

    page = (html / "exceptions.html").read_text(encoding="utf-8")
    classes = [n for n, v in vars(exc).items() if isinstance(v, type) and issubclass(v, BaseException)
               and v.__module__ == exc.__name__]
    assert classes
    missing = [n for n in classes if f'id="octoolbox.{n}"' not in page and f'id="octoolbox.exceptions.{n}"' not in page]
    assert not missing, missing
