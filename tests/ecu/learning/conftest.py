"""Fixtures of the learning-environment tests."""
from __future__ import annotations

import pytest

from plant.fmu_build import ensure_fmu


@pytest.fixture(scope="session")
def fmu_path():
    """The plant's FMU (built into the rig's cache on first use)."""
    return ensure_fmu()
