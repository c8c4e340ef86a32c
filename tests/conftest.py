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
    # The desk sentences: preprocess adds a collected split's desk paraphrases to paraphrases.json (test_preprocess).
    cfg = CollectConfig(episodes=2, seed=7, chain_length=1, instructions="desk")
    summary = collect(out, cfg)
    return out, cfg, summary


@pytest.fixture(scope="session")
def desk_h5(desk_data, tmp_path_factory):
    """``desk_data`` preprocessed with the packaged MiniLM sentence embeddings."""
    from el3dd_core.data.preprocess import PreprocessConfig, preprocess
    from el3dd_core.encoders.text import load_sbert

    dst = tmp_path_factory.mktemp("h5train")
    preprocess(desk_data[0], dst, PreprocessConfig(), text_encoders=(load_sbert("minilm"),))
    return dst


TINY_POLICY = dict(embedding_dim=24, num_heads=2, backbone="cnn", cnn_width=8, image_size=32, text_tokens=1,
                   num_vl_attn_layers=1, num_proprio_layers=1, num_scene_cross_layers=1, num_self_attn_layers=1,
                   num_branch_layers=1, fps_factor=8, inference_steps=5)


@pytest.fixture(scope="session")
def tiny_policy(desk_h5, tmp_path_factory):
    """A tiny desk policy trained for 2 steps: for tests of what consumes a policy, not of its quality."""
    from el3dd_core.policy.configuration import PolicyConfig
    from el3dd_core.training.train_policy import TrainConfig, train

    run = tmp_path_factory.mktemp("tiny_policy") / "run"
    train(desk_h5, run, TrainConfig(steps=2, batch_size=2, checkpoint_every=2, val_every=0, val_fraction=0.0, seed=0),
          policy_config=PolicyConfig(**TINY_POLICY))
    return run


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
