"""README's two set-up commands stay true: CI runs README's test command, and the main
job's command names a real subcommand with defaults."""

import os
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _readme_commands():
    text = (ROOT / "README.md").read_text()
    section = text.split("## Set up on a fresh machine", 1)[1].split("## Usage", 1)[0]
    return re.findall(r"```bash\n(.*?)\n```", section, re.S)


def test_ci_runs_the_readme_test_command():
    install, test = _readme_commands()[:2]
    ci = (ROOT / ".ci" / "run").read_text()
    assert test.strip() in [line.strip() for line in ci.splitlines()]
    assert 'pip install --quiet -e ".[test]"' in ci and 'pip install -e ".[test]"' in install


def test_main_job_is_eval_with_its_defaults():
    install, _ = _readme_commands()[:2]
    assert install.strip().endswith("&& dualguard eval")
    from tools.eval_tool import EvalCommand

    defaults = EvalCommand()
    assert defaults.track == "rc_lab" and defaults.controllers == "all"


def test_the_library_example_runs():
    """README's library example, as written: one DualGuard plan on rc_lab at the BRT's
    auto threshold, with a control inside the model's bounds."""
    import numpy as np

    from dualguard import racing

    text = (ROOT / "README.md").read_text()
    (example,) = re.findall(r"As a library:\n\n```python\n(.*?)\n```", text, re.S)
    scope = {}
    exec(compile(example, "README.md (library example)", "exec"), scope)
    setup, config, u = scope["setup"], scope["config"], np.asarray(scope["u"])
    assert config.name == "dualguard" and config.filter_samples and config.filter_output
    assert config.filter_threshold == racing.auto_threshold(setup.guard, config.model, config.dt)
    # The figure the README gives for it.
    assert f"`dualguard.filters.recommended_threshold`; {config.filter_threshold:.2f} on `rc_lab`" in text
    lo, hi = config.model.control_bounds()
    assert u.shape == (2,) and np.all(np.isfinite(u)) and np.all((u >= lo) & (u <= hi))
    assert scope["info"].costs.shape == (config.samples,)


def test_the_controller_example_continues_the_library_example():
    """README's Controller example, run after the library example as written: its first
    control is the library example's plan's (the same config, key and starting state)."""
    import numpy as np

    text = (ROOT / "README.md").read_text()
    (example,) = re.findall(r"As a library:\n\n```python\n(.*?)\n```", text, re.S)
    (controller,) = re.findall(r"```python\n(from dualguard.controller import Controller\n.*?)\n```", text, re.S)
    scope = {}
    exec(compile(example, "README.md (library example)", "exec"), scope)
    planned = np.asarray(scope["u"])
    exec(compile(controller, "README.md (Controller example)", "exec"), scope)
    assert isinstance(scope["u"], np.ndarray)
    np.testing.assert_array_equal(scope["u"], planned)


def test_the_suite_takes_a_worker_a_core_on_the_cpu_and_none_on_a_gpu(monkeypatch):
    """``-n auto`` (pyproject's addopts) asks tests/conftest.py how many workers to start."""
    from tests.conftest import MAX_WORKERS, pytest_xdist_auto_num_workers

    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert 1 <= pytest_xdist_auto_num_workers(None) <= min(MAX_WORKERS, os.cpu_count())
    for gpu in ("cuda", "cuda,cpu", "gpu"):
        monkeypatch.setenv("JAX_PLATFORMS", gpu)
        assert pytest_xdist_auto_num_workers(None) == 0, gpu
