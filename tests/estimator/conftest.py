"""Fixtures of the estimator tests: the test plugin package without installing it, and a
torch build without CUDA."""

from __future__ import annotations

import pytest

from tests.plugin_env import PLUGIN_DIR, plugin_environ

__all__ = ["PLUGIN_DIR", "no_cuda", "plugin_env"]


@pytest.fixture(scope="session")
def plugin_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Environment for a child process in which the plugin fixture's estimators are registered."""
    return plugin_environ(tmp_path_factory.mktemp("plugin_site"))


@pytest.fixture()
def no_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """Torch as a build without CUDA sees itself, whatever this machine has."""
    import torch

    monkeypatch.setattr(torch.backends.cuda, "is_built", lambda: False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
