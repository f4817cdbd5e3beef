"""Fixtures of the MQTT tests: one mosquitto per module and two lockstep daemons on it.

Daemon ``cella`` serves fr3 alone; ``cellb`` serves lite6 and ur5 (no gripper): two cells, one
broker, one address space.
"""

from __future__ import annotations

import pytest
from mqtt_util import Client, running_broker, running_daemon


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    with running_broker(tmp_path_factory.mktemp("broker")) as b:
        yield b


@pytest.fixture(scope="module")
def cella(broker, tmp_path_factory):
    with running_daemon(tmp_path_factory.mktemp("cella"), "cella", ["fr3"], broker) as d:
        yield d


@pytest.fixture(scope="module")
def cellb(broker, tmp_path_factory):
    with running_daemon(tmp_path_factory.mktemp("cellb"), "cellb", ["lite6", "ur5"], broker) as d:
        yield d


@pytest.fixture
def client(broker):
    c = Client(broker)
    yield c
    c.close()
