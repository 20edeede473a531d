"""Motion models from Python: Q composes over split intervals for the continuous-noise models."""

import numpy as np
import pytest

import tiptrack as tt


@pytest.mark.parametrize("model", [tt.ConstantVelocity(50.0), tt.ConstantAcceleration(1e4), tt.Singer(1.5, 300.0)], ids=repr)
@pytest.mark.parametrize("a,b", [(16_666_667, 25_000_000), (1, 7), (0, 10_000_000), (333, 999_999_667)])
def test_q_composes(model, a, b):  # type: ignore[no-untyped-def]
    whole = model.process_noise(a + b)
    fb = model.transition(b)
    split = fb @ model.process_noise(a) @ fb.T + model.process_noise(b)
    assert np.max(np.abs(whole - split)) <= 1e-10 * np.max(np.abs(whole))
    assert np.allclose(model.transition(a + b), fb @ model.transition(a), rtol=1e-12, atol=0)


def test_discrete_white_noise_would_not_compose():  # type: ignore[no-untyped-def]
    """Why the continuous model is the default: the DWNA Q breaks the identity above."""
    def dwna(t: float) -> np.ndarray:
        q1 = np.array([[t**4 / 4, t**3 / 2], [t**3 / 2, t**2]])
        return np.kron(q1, np.eye(3))

    t = 0.02
    f = tt.ConstantVelocity(1.0).transition(int(t * 1e9))
    assert np.max(np.abs(dwna(2 * t) - (f @ dwna(t) @ f.T + dwna(t)))) > 0.1 * np.max(np.abs(dwna(2 * t)))


def test_cv_matrices_match_the_textbook():  # type: ignore[no-untyped-def]
    t = 0.05
    m = tt.ConstantVelocity(7.0)
    q1 = 7.0 * np.array([[t**3 / 3, t**2 / 2], [t**2 / 2, t]])
    assert np.allclose(m.process_noise(50_000_000), np.kron(q1, np.eye(3)), rtol=1e-14, atol=0)
    assert np.allclose(m.transition(50_000_000), np.kron(np.array([[1, t], [0, 1]]), np.eye(3)))


def test_bad_parameters_are_config_errors():  # type: ignore[no-untyped-def]
    with pytest.raises(tt.ConfigError, match="q = -1"):
        tt.ConstantVelocity(-1.0)
    with pytest.raises(tt.ConfigError, match="alpha"):
        tt.Singer(0.0, 1.0)
