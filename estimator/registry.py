"""Name -> estimator factory registry, extended by entry points of other packages.

The built-in estimators load on first use (`BUILTIN` names the module of each): listing them,
or running `oracle`, never imports torch, which only the learned estimators need.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from estimator.base import Estimator
from estimator.exceptions import UnknownEstimatorError

#: Entry-point group through which other installed packages add estimators. Each entry point
#: names a factory ``f(**options) -> Estimator``.
ENTRY_POINT_GROUP = "haptic_rcnn_teleop.estimators"

Factory = Callable[..., Estimator]
_REGISTRY: dict[str, Factory] = {}

#: Built-in estimator name -> "module:class" that implements it (imported on first use).
BUILTIN: dict[str, str] = {
    "armax": "estimator.estimators.armax:ArmaxEstimator",
    "momentum": "estimator.estimators.momentum:MomentumObserver",
    "oracle": "estimator.estimators.oracle:OracleEstimator",
    "rcnn": "estimator.estimators.rcnn:RCNNEstimator",
    "tool-lstm": "estimator.estimators.rcnn:ToolLSTMEstimator",
    "video-lstm": "estimator.estimators.rcnn:VideoLSTMEstimator",
    "zero": "estimator.estimators.zero:ZeroEstimator",
}


def register(name: str) -> Callable[[Factory], Factory]:
    """Decorator: register a factory (usually an Estimator subclass) under `name`."""

    def deco(factory: Factory) -> Factory:
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise ValueError(f"estimator {name!r} is already registered")
        _REGISTRY[name] = factory
        if isinstance(factory, type) and issubclass(factory, Estimator):
            factory.name = name
        return factory

    return deco


def _plugins() -> dict[str, Any]:
    """The entry points of other packages, by name (loaded only when used)."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available() -> list[str]:
    """Names of every registered estimator, built-in and from entry points (none is loaded)."""
    return sorted(set(_REGISTRY) | set(BUILTIN) | set(_plugins()))


def factory(name: str) -> Factory:
    """The factory registered as `name`, importing its module on first use.

    Raises:
        UnknownEstimatorError: No estimator is registered as `name`.
    """
    if name not in _REGISTRY and name in BUILTIN:
        module, _, attr = BUILTIN[name].partition(":")
        _REGISTRY[name] = getattr(importlib.import_module(module), attr)
    if name not in _REGISTRY:
        plugin = _plugins().get(name)
        if plugin is not None:
            _REGISTRY[name] = plugin.load()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownEstimatorError(
            f"unknown estimator {name!r}; available: {', '.join(available())}"
        ) from None


def takes_model(name: str) -> bool | None:
    """Whether estimator `name` reads a model file (`Estimator.takes_model`), without
    building it; None when its factory does not say (a plugin function, or a class that
    leaves the default).

    Raises:
        UnknownEstimatorError: No estimator is registered as `name`.
    """
    flag = getattr(factory(name), "takes_model", None)
    return flag if isinstance(flag, bool) else None


def option_names(name: str) -> frozenset[str] | None:
    """The keyword options estimator `name`'s factory reads, from its signature, without
    building it; None when that cannot be told (a catch-all ``**kwargs`` may read any key).

    A catch-all spelled ``**_`` says the keys it takes are ignored: the built-in estimators
    take one that way, so that one set of options (``model``, ``device``) can be handed to
    any of them; their named parameters are then all they read.

    Raises:
        UnknownEstimatorError: No estimator is registered as `name`.
    """
    try:
        params = inspect.signature(factory(name)).parameters.values()
    except (TypeError, ValueError):  # a builtin or C callable without a signature
        return None
    named = set()
    for p in params:
        if p.kind is inspect.Parameter.VAR_KEYWORD and p.name != "_":
            return None
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY):
            named.add(p.name)
    return frozenset(named)


def create(name: str, **options: Any) -> Estimator:
    """Build the estimator registered as `name` with keyword options (e.g. model=PATH)."""
    est = factory(name)(**options)
    if not est.name:
        est.name = name
    return est
