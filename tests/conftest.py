import os
import sys

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")


class _NoSimulator:
    """DREAMER_SAC_NO_SIMULATOR=1 (make test-fast): importing metadrive fails, so a test that needs
    the simulator but lacks the ``simulator`` marker fails loudly instead of slowing the fast loop."""

    def find_spec(self, name, path=None, target=None):
        if name == "metadrive" or name.startswith("metadrive."):
            raise ImportError(f"{name}: the simulator is off in this run (DREAMER_SAC_NO_SIMULATOR=1); "
                              f"mark the test @pytest.mark.simulator")
        return None


if os.environ.get("DREAMER_SAC_NO_SIMULATOR") == "1":
    sys.meta_path.insert(0, _NoSimulator())


def pytest_collection_modifyitems(items):
    """A test that takes the real-simulator fixture is a simulator test, marked or not."""
    for item in items:
        if "driving_env" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.simulator)


class _OneEngine:
    """MetaDrive allows one engine per process: hand out one env at a time, closing the last."""

    def __init__(self):
        self.env = None
        self.key = None

    def get(self, config=None, scenarios="train"):
        from dreamer_sac.envs.driving import MetaDriveCCEnv

        key = (repr(config), scenarios)
        if self.env is not None and self.key == key:
            return self.env
        self.close()
        self.env = MetaDriveCCEnv(config, scenarios=scenarios)
        self.key = key
        return self.env

    def close(self):
        if self.env is not None:
            self.env.close()
            self.env = None
            self.key = None


_ENGINE = _OneEngine()


@pytest.fixture
def driving_env():
    """``driving_env(config=None, scenarios="train")`` -> the process's single MetaDrive env."""
    return _ENGINE.get


@pytest.fixture(scope="session", autouse=True)
def _close_engine():
    yield
    _ENGINE.close()


@pytest.fixture(scope="module")
def one_thread():
    """Tiny networks: intra-op threading only adds contention on shared CPU cores (~30x slower).
    Use with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
