"""Fixtures of the plant tests: the two built-in models, loaded once per session."""

from __future__ import annotations

import pytest

from flexinv.solvers.model import load_model


@pytest.fixture(scope="session")
def robot():
    return load_model()


@pytest.fixture(scope="session")
def cart():
    return load_model("cart_flexible_beam")
