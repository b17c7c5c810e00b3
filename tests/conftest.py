import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "python"))
os.environ.setdefault("MPLBACKEND", "Agg")

from afar_blocks.core.paths import testbed_dir  # noqa: E402


@pytest.fixture(scope="session")
def testbed():
    """The folder of real AFAR flight records (../shared/data/afar-testbed)."""
    return testbed_dir(required=True)


@pytest.fixture(scope="session")
def repo():
    return REPO


@pytest.fixture(scope="session")
def venv_python():
    py = REPO / ".venv" / "bin" / "python"
    return str(py if py.exists() else sys.executable)


@pytest.fixture(scope="session")
def installed(tmp_path_factory):
    """gr-afar installed by CMake into a fresh prefix, once per session (tests/afar_install.py)."""
    from afar_install import install
    return install(tmp_path_factory.mktemp("install"))
