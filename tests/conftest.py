import os

import numpy as np
import pytest

# Under CI=true a test whose data or library is missing fails; it never skips.
_CI = os.environ.get("CI") == "true"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):  # type: ignore[no-untyped-def]
    outcome = yield
    rep = outcome.get_result()
    if _CI and rep.skipped and not hasattr(rep, "wasxfail"):
        rep.outcome = "failed"
        rep.longrepr = f"skipped under CI=true (its data or library is missing): {rep.longrepr}"


@pytest.hookimpl(hookwrapper=True)
def pytest_collectreport(report):  # type: ignore[no-untyped-def]
    yield
    if _CI and report.skipped:
        report.outcome = "failed"
        report.longrepr = f"module skipped under CI=true (its data or library is missing): {report.longrepr}"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261214)


def cv_truth(model, dts_ns, rng, v0_sigma=20.0):  # type: ignore[no-untyped-def]
    """Exact samples of the model's own process at the given intervals (x ← F x + w)."""
    n = len(dts_ns) + 1
    x = np.zeros((n, model.dim))
    x[0, 3:6] = rng.normal(0, v0_sigma, 3)
    for k, dt in enumerate(dts_ns, start=1):
        f, q = model.transition(int(dt)), model.process_noise(int(dt))
        w = np.linalg.cholesky(q) @ rng.standard_normal(model.dim) if dt > 0 else 0.0
        x[k] = f @ x[k - 1] + w
    return x
