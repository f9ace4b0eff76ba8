"""Suite-wide test settings."""

import os

from hypothesis import HealthCheck, settings

# Property tests draw the same examples on every run (a failure is reproducible and CI never
# fails on a fresh random draw); run with HYPOTHESIS_PROFILE=explore for new random examples.
# No per-example deadline and no too-slow health check: both judge wall-clock time, which says
# something about the host (CI's is slower and shared), nothing about the code under test.
_HOST_INDEPENDENT = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow]}
settings.register_profile("default", derandomize=True, **_HOST_INDEPENDENT)
settings.register_profile("explore", derandomize=False, **_HOST_INDEPENDENT)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
