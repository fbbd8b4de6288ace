"""Shared fixtures of the Python tests: one usmd per test module, a client per test."""

import sys
import pathlib

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from harness import Server  # noqa: E402
from usm_client import Client  # noqa: E402


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A real `usmd serve` on free loopback ports, shared by a module's tests."""
    s = Server(tmp_path_factory.mktemp("rec"))
    yield s
    s.stop(15)


@pytest.fixture
def client(server):
    """A client of the module's server (Zenoh and REST)."""
    c = Client(connect=[server.zenoh], http=server.http, timeout=5.0)
    yield c
    c.close()
