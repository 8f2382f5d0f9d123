"""Test configuration: JAX on the CPU unless ``JAX_PLATFORMS`` says otherwise (``cuda`` runs
the compiled Pallas kernel in tests/test_mppi.py), deterministic hypothesis runs, the
number of pytest-xdist workers ``-n auto`` (pyproject's default) starts, and the order in
which they get the test files."""

import collections
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True)
settings.load_profile("ci")


MAX_WORKERS = 4  # each worker compiles its own MJX loops, a few GB of memory at their peak


def pytest_xdist_auto_num_workers(config):
    """Workers for ``-n auto``: one per core this process may use, at most MAX_WORKERS;
    none (everything in this process) when the tests run on a GPU, which a second JAX
    process could not share (each takes most of its memory)."""
    if set(os.environ["JAX_PLATFORMS"].split(",")) - {"cpu"}:
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(MAX_WORKERS, cores))


def pytest_collection_modifyitems(items):
    """Files with the most ``slow`` tests first, the rest in their usual order.

    ``--dist loadfile`` hands whole files to the workers in collection order, so the
    longest files start first and the short ones fill in at the end, instead of one
    worker finishing a long file alone while the other waits. The order within a file
    is kept (sorting is stable).
    """
    slow = collections.Counter(item.path for item in items if item.get_closest_marker("slow"))
    items.sort(key=lambda item: -slow[item.path])
