"""Deployment of a trained CoNN controller.

* :func:`controller_function` -- the whole controller (network up to ``lam_hat[0]``, ``q``,
  the exact box QP) as one CasADi Function ``x -> u``;
* :func:`generate_c` -- its C code, compiled into a shared library and a latency harness;
  :class:`ExportedController` calls the library from Python;
* :func:`export_onnx`, :func:`check_onnx` -- the network as ONNX (optional extra ``onnx``);
* :func:`export_controller` -- any of these into a folder with a README (``octoolbox export``).
"""

from .bundle import TARGETS, export_controller
from .casadi_export import QP_METHODS, controller_function
from .codegen import ExportedController, GeneratedC, HarnessTiming, generate_c


def __getattr__(name):  # the ONNX export imports torch: load it on first use
    if name in ("check_onnx", "export_onnx"):
        from . import onnx_export

        return getattr(onnx_export, name)
    raise AttributeError(f"module 'octoolbox.export' has no attribute {name!r}")

__all__ = [
    "ExportedController",
    "GeneratedC",
    "HarnessTiming",
    "QP_METHODS",
    "TARGETS",
    "check_onnx",
    "controller_function",
    "export_controller",
    "export_onnx",
    "generate_c",
]
