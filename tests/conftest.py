"""Fixtures for the end-to-end tests: real processes, real Zenoh on loopback, fresh namespaces."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import RouterProcess, unique_namespace

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def router() -> Iterator[list[str]]:
    """A private Zenoh router process on 127.0.0.1:<free port>; yields its endpoints."""
    with RouterProcess() as endpoints:
        yield endpoints


@pytest.fixture
def namespace() -> str:
    return unique_namespace()


@pytest.fixture
def client(router: list[str]) -> Iterator[zenoh.Session]:
    """The test's own Zenoh session, a client of the router."""
    with zenoh.open(ZenohSettings(mode="client", connect=router).to_config()) as session:
        yield session
