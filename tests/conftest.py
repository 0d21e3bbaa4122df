"""Shared test configuration: Hypothesis profiles.

The default run is bounded (``bounded``: 200 examples per property test that does not set
its own count, no deadline). ``HYPOTHESIS_PROFILE=long python -m pytest tests/test_hostile.py``
runs the hostile-input property tests with 10,000 examples each.
"""

import os

from hypothesis import HealthCheck, settings

settings.register_profile("bounded", max_examples=200, deadline=None)
settings.register_profile(
    "long", max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "bounded"))
