"""Test configuration: JAX on the CPU unless ``JAX_PLATFORMS`` says otherwise (``cuda`` runs
the compiled Pallas kernel in tests/test_mppi.py), deterministic hypothesis runs."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True)
settings.load_profile("ci")
