"""The estimator registry: what each estimator declares about its model file."""

from typing import Any

import numpy as np
import pytest

from estimator import registry
from estimator.base import Estimator
from estimator.exceptions import UnknownEstimatorError
from teleop.session import DEFAULT_MODEL_FILES


def test_built_in_estimators_say_whether_they_read_a_model_file() -> None:
    """oracle, zero and momentum read none; every learned estimator (each name with a
    shipped model file) reads one."""
    for name in ("oracle", "zero", "momentum"):
        assert registry.takes_model(name) is False, name
    for name in ("rcnn", "tool-lstm", "video-lstm", "armax", *DEFAULT_MODEL_FILES):
        assert registry.takes_model(name) is True, name


def test_an_estimator_that_does_not_say_is_unknown_not_refused(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A plugin class that leaves `takes_model` at its default, or a plain factory
    function, gives None (a model is passed on unchecked); an unknown name raises."""

    class Plugin(Estimator):
        def __init__(self, **_: Any) -> None:
            pass

        def reset(self) -> None:
            pass

        def update(self, observation: Any) -> np.ndarray:
            return np.zeros(6)

    registry.available()  # built-ins in before the copy
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    registry.register("plugin-class")(Plugin)
    registry.register("plugin-function")(lambda **options: Plugin())
    assert registry.takes_model("plugin-class") is None
    assert registry.takes_model("plugin-function") is None
    with pytest.raises(UnknownEstimatorError, match="unknown estimator 'nope'"):
        registry.takes_model("nope")
