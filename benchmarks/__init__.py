"""octoolbox's benchmarks: ``python benchmarks/bench.py`` (see bench.py). Not installed with the package."""
