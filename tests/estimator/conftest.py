"""Fixtures of the estimator tests: the test plugin package without installing it, a torch
build without CUDA, and one torch thread per module."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.plugin_env import PLUGIN_DIR, plugin_environ

__all__ = ["PLUGIN_DIR", "no_cuda", "one_torch_thread", "plugin_env"]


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


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """One torch thread for a test module (`pytestmark = pytest.mark.usefixtures(...)`): the
    tiny models gain nothing from more, and on shared cores two spinning threads made the
    training tests several times slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
