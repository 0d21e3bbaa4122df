"""Studies: a problem's reproduction declared as data, run by one generic runner.

A problem module (``problems/NAME.py`` or a user's file) defines ``make_study() -> Study``
beside ``make_problem()``; ``octoolbox reproduce NAME`` (:func:`reproduce`) generates the
training data, trains the study's CoNN variants, runs every closed loop once, checks the
study's :class:`Target` rows and draws the figures from the stored runs.

Modules: :mod:`~octoolbox.study.spec` (the dataclasses), :mod:`~octoolbox.study.evaluate`
(the closed loops), :mod:`~octoolbox.study.report` (acceptance rows, the printed table),
:mod:`~octoolbox.study.figures` and :mod:`~octoolbox.study.runner`.
"""

from .spec import Network, Run, Study, Target, TestStates, TrainingStates, Variant
from .runner import reproduce

__all__ = ["Network", "Run", "Study", "Target", "TestStates", "TrainingStates", "Variant", "reproduce"]
