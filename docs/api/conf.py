"""Sphinx configuration of the octoolbox API reference.

Build (from the repository root)::

    python -m sphinx -W --keep-going -b html docs/api docs/api/_build

The reference is generated from the numpydoc docstrings by ``sphinx.ext.autodoc`` and
``numpydoc``; nothing is mocked, so the package and its dependencies must be installed.
"""

from __future__ import annotations

import importlib
import inspect
import os
import sys

from docutils.parsers.rst import Directive
from docutils.statemachine import StringList

# The checkout's package, also when it is not installed in the environment.
sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

import octoolbox  # noqa: E402

# Resolve the package's lazily loaded names now, so that a submodule that autodoc imports
# later (octoolbox.reproduce) cannot shadow the function of the same name.
for _name in dir(octoolbox):
    getattr(octoolbox, _name)

project = "octoolbox"
author = "octoolbox authors"
release = version = octoolbox.__version__

extensions = ["sphinx.ext.autodoc", "numpydoc"]

root_doc = "index"
exclude_patterns = ["_build", "README.md"]
templates_path: list[str] = []
html_static_path: list[str] = []
html_theme = "alabaster"

nitpicky = False
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True

# numpydoc renders the Parameters/Returns/... sections; autodoc's :members: lists the
# methods, so numpydoc must not add its own member tables (they would duplicate them).
numpydoc_show_class_members = False
numpydoc_show_inherited_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False


class PublicNames(Directive):
    """``.. octoolbox-names:: MODULE [MODULE ...]``: document every public name of the first
    importable ``MODULE`` (its ``__all__``, else the public objects it defines).

    A name that the top-level package exports is documented as ``octoolbox.<name>``, the
    way the rest of the reference and the docstrings' cross-references spell it; any other
    name as ``MODULE.<name>``. The module docstring comes first. Used for the pages whose
    contents should follow the code (the problem library, the exceptions and the studies).
    """

    required_arguments = 1
    optional_arguments = 8

    def run(self):
        errors = []
        for modname in self.arguments:
            try:
                module = importlib.import_module(modname)
            except ImportError as exc:
                errors.append(f"{modname}: {exc}")
                continue
            if getattr(module, "__file__", None) is None:  # a bare folder (namespace package)
                errors.append(f"{modname}: no __init__.py")
                continue
            break
        else:
            raise self.error("octoolbox-names: none of the modules imports: " + "; ".join(errors))
        names = getattr(module, "__all__", None)
        if names is None:
            names = [
                name for name, value in vars(module).items()
                if not name.startswith("_") and getattr(value, "__module__", None) == module.__name__
            ]
        # :no-index: on the module: octoolbox.reproduce is both a module and the function
        # the package exports under that name.
        lines = [f".. automodule:: {module.__name__}", "   :no-index:", ""]
        for name in names:
            value = getattr(module, name)
            exported = getattr(octoolbox, name, None) is value
            target = f"octoolbox.{name}" if exported else f"{module.__name__}.{name}"
            if inspect.isclass(value) and issubclass(value, BaseException):
                lines += [f".. autoexception:: {target}", "   :show-inheritance:"]
            elif inspect.isclass(value):
                lines += [f".. autoclass:: {target}", "   :members:"]
            elif callable(value):
                lines += [f".. autofunction:: {target}"]
            else:
                lines += [f".. autodata:: {target}", "   :no-value:"]
            lines.append("")
        source, _ = self.state_machine.get_source_and_line(self.lineno)
        self.state_machine.insert_input(StringList(lines, source=source), source)
        return []


def setup(app):
    app.add_directive("octoolbox-names", PublicNames)
    return {"parallel_read_safe": True}
