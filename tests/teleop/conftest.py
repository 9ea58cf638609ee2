"""Fixtures of the teleop tests."""

from __future__ import annotations

import pytest

from tests.plugin_env import plugin_environ


@pytest.fixture(scope="session")
def plugin_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """Environment for `estimator serve` children that can host the test plugin estimators
    (nan-estimator, hang-estimator, counter-estimator); see tests/plugin_env.py."""
    return plugin_environ(tmp_path_factory.mktemp("plugin_site"))
