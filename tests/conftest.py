"""Suite-wide test settings."""

import os

from hypothesis import settings

# Property tests draw the same examples on every run (a failure is reproducible and CI never
# fails on a fresh random draw); run with HYPOTHESIS_PROFILE=explore for new random examples.
settings.register_profile("default", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
