import os

from hypothesis import HealthCheck, settings

# CI machines are shared and slow: no per-example deadline, a fixed example budget, and
# derandomized examples so that a CI run is reproducible (explore with --hypothesis-seed).
settings.register_profile("vmnbench", deadline=None, max_examples=60, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "vmnbench"))
