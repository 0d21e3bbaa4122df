"""octoolbox's library of declared problems (installed as ``octoolbox.problems``).

Each module defines ``make_problem(...) -> ControlAffineProblem`` and says where its
parameters come from; a module that also defines ``make_study() -> Study`` declares the
study ``octoolbox reproduce NAME`` runs (training states, network, test states, runs and
acceptance targets, as data). Load them with ``octoolbox.load_problem("name")`` and
``octoolbox.load_study("name")``.
"""
