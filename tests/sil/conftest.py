import multiprocessing
import shutil
import tempfile

import pytest
from sil_helpers import X0

from sotif.sil import BusConfig, CanPlant


@pytest.fixture
def channel():
    # Short paths: a Unix socket's path holds at most 107 bytes.
    folder = tempfile.mkdtemp(prefix="sil-")
    yield BusConfig(channel=folder)
    shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture
def spawn(channel):
    """Starts plants in their own processes on the test's private channel; stops them after it."""
    plants = []

    def make(x0=X0, **kwargs) -> CanPlant:
        plant = CanPlant.spawn(channel, x0, **kwargs)
        plants.append(plant)
        return plant

    yield make
    for plant in plants:
        plant.close()
    assert not multiprocessing.active_children(), "a plant process outlived its test"
