"""The estimator registry: what each estimator declares about its model file and options."""

from typing import Any

import numpy as np
import pytest

from estimator import registry
from estimator.base import Estimator
from estimator.exceptions import UnknownEstimatorError
from estimator.resources import SHIPPED_MODEL_FILES


def test_built_in_estimators_say_whether_they_read_a_model_file() -> None:
    """oracle, zero and momentum read none; every learned estimator (each name with a
    shipped model file) reads one."""
    for name in ("oracle", "zero", "momentum"):
        assert registry.takes_model(name) is False, name
    for name in ("rcnn", "tool-lstm", "video-lstm", "armax", *SHIPPED_MODEL_FILES):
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


def test_option_names_come_from_the_factory_signature(monkeypatch: pytest.MonkeyPatch) -> None:
    """The built-ins read their named parameters (their ``**_`` ignores the rest); a factory
    with a named ``**kwargs`` may read anything (None); an unknown name raises."""
    assert registry.option_names("rcnn") == {"model", "device"}
    assert registry.option_names("tool-lstm") == {"model", "device"}  # inherited __init__
    assert registry.option_names("armax") == {"model"}
    assert registry.option_names("zero") == {"frames"}  # how many frames it says it reads
    assert "gain_per_s" in (registry.option_names("momentum") or ())

    def reads_anything(**options: Any) -> Estimator:
        raise AssertionError("not built")

    def reads_two(gain: float = 1.0, *, mode: str = "a", **_: Any) -> Estimator:
        raise AssertionError("not built")

    registry.available()
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    registry.register("reads-anything")(reads_anything)
    registry.register("reads-two")(reads_two)
    assert registry.option_names("reads-anything") is None
    assert registry.option_names("reads-two") == {"gain", "mode"}
    with pytest.raises(UnknownEstimatorError, match="unknown estimator 'nope'"):
        registry.option_names("nope")
