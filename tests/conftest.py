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


@pytest.fixture(scope="session")
def desk_data(tmp_path_factory):
    """A tiny collect output (2 episodes of 1 subtask), shared by the data tests."""
    from el3dd_core.data.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("desk")
    cfg = CollectConfig(episodes=2, seed=7, chain_length=1)
    summary = collect(out, cfg)
    return out, cfg, summary


@pytest.fixture(scope="session")
def tiny_clip_name(tmp_path_factory):
    """A random-weight, 1-layer open_clip config (no download), registered under a test name."""
    import json

    import open_clip

    d = tmp_path_factory.mktemp("clipcfg")
    cfg = {"embed_dim": 32, "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
           "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}
    (d / "el3dd-tiny-clip.json").write_text(json.dumps(cfg))
    open_clip.add_model_config(d / "el3dd-tiny-clip.json")
    return "el3dd-tiny-clip"


@pytest.fixture(scope="session")
def tiny_rn_name(tmp_path_factory):
    """A random-weight CLIP ResNet with [1, 1, 1, 1] layers of width 8 (res3 = 64 channels)."""
    import json

    import open_clip

    d = tmp_path_factory.mktemp("rncfg")
    cfg = {"embed_dim": 32, "vision_cfg": {"image_size": 64, "layers": [1, 1, 1, 1], "width": 8},
           "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}
    (d / "el3dd-tiny-rn.json").write_text(json.dumps(cfg))
    open_clip.add_model_config(d / "el3dd-tiny-rn.json")
    return "el3dd-tiny-rn"
