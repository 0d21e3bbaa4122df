"""octoolbox's library of declared problems (installed as ``octoolbox.problems``).

Each module defines ``make_problem(...) -> ControlAffineProblem`` and says where its
parameters come from. Load one with ``octoolbox.load_problem("name")``.
"""
