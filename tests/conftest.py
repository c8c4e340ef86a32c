import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("EL3DD_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
REFERENCE = SHARED / "reference"


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    if not REFERENCE.is_dir():
        pytest.skip("shared/reference (CALVIN conformance data) is not present in this checkout")
    return REFERENCE


@pytest.fixture(scope="module")
def desk():
    from el3dd_core.sim.desk_env import DeskEnv

    env = DeskEnv(render=())
    yield env
    env.close()
