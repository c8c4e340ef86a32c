import os
import subprocess
import sys


import pytest
import torch
from safetensors.torch import load_file

from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.training.train_policy import TrainConfig, ema_decay_at, learning_rate, split_files, train, unfinished_schedule

TINY = dict(embedding_dim=24, num_heads=2, backbone="cnn", cnn_width=8, image_size=32, text_tokens=1,
            num_vl_attn_layers=1, num_proprio_layers=1, num_scene_cross_layers=1, num_self_attn_layers=1,
            num_branch_layers=1, fps_factor=8, inference_steps=5)


@pytest.fixture(scope="module")
def h5data(desk_h5):
    return desk_h5


def _cfg(**kw):
    base = dict(steps=4, batch_size=4, checkpoint_every=2, val_every=4, val_fraction=0.0, val_samples=2, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def _resumed_equals_uninterrupted(data, tmp_path, **cfg) -> dict:
    """Train 4 steps in one go and 2 + 2 with a resume between (into ``part``); assert the final
    weights are bit-identical and return them."""
    full = train(data, tmp_path / "full", _cfg(**cfg), policy_config=PolicyConfig(**TINY))
    assert full["step"] == 4
    train(data, tmp_path / "part", _cfg(steps=2, **cfg), policy_config=PolicyConfig(**TINY))
    train(data, tmp_path / "part", _cfg(steps=4, **cfg), resume=True, policy_config=PolicyConfig(**TINY))
    a = load_file(str(tmp_path / "full" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "final" / "model.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    if (tmp_path / "full" / "final_ema").exists():  # the moving average continues across the resume too
        ea = load_file(str(tmp_path / "full" / "final_ema" / "model.safetensors"))
        eb = load_file(str(tmp_path / "part" / "final_ema" / "model.safetensors"))
        assert any(not torch.equal(ea[k], a[k]) for k in a)
        for k in ea:
            assert torch.equal(ea[k], eb[k]), k
    return a


def test_resume_equals_uninterrupted(h5data, tmp_path):
    _resumed_equals_uninterrupted(h5data, tmp_path)


def test_resume_with_ema_equals_uninterrupted(h5data, tmp_path):
    """The EMA's foreach update pairs each average with its weight; a resume loads the average anew."""
    _resumed_equals_uninterrupted(h5data, tmp_path, ema_decay=0.9, val_every=0)


def test_refuses_existing_run_and_unprocessed_data(h5data, tmp_path):
    from el3dd_core.data.calvin_split import DataError

    train(h5data, tmp_path / "r", _cfg(steps=1, val_every=0), policy_config=PolicyConfig(**TINY))
    with pytest.raises(ValueError, match="already holds a training run"):
        train(h5data, tmp_path / "r", _cfg(steps=1), policy_config=PolicyConfig(**TINY))
    with pytest.raises(DataError, match="not a preprocessed"):
        train(tmp_path, tmp_path / "x", _cfg(), policy_config=PolicyConfig(**TINY))
    with pytest.raises(DataError, match="no instruction embedding"):
        train(h5data, tmp_path / "y", _cfg(text_embedding="clip_nope"), policy_config=PolicyConfig(**TINY))


def test_validation_metrics_are_logged(h5data, tmp_path):
    out = train(h5data, tmp_path / "v", _cfg(steps=2, val_every=2, val_fraction=0.5), policy_config=PolicyConfig(**TINY))
    last = out["history"][-1]
    assert {"val_pos_mm", "val_rot_deg", "val_gripper_acc"} <= set(last) and last["val_pos_mm"] > 0


def test_split_keeps_whole_episodes():
    files = [f"episodes/ann_{i:06d}.h5" for i in range(10)]
    tr, va = split_files(files, 0.2)
    assert len(va) == 2 and not set(tr) & set(va) and len(tr) + len(va) == 10


_DDP = r"""
import sys, torch
from el3dd_core.policy.configuration import PolicyConfig
from el3dd_core.training.train_policy import TrainConfig, train
cfg = TrainConfig(steps=3, batch_size=4, checkpoint_every=0, val_every=0, val_fraction=0.0, seed=5, compile=sys.argv[3])
train(sys.argv[1], sys.argv[2], cfg, policy_config=PolicyConfig(**%r))
# Every process returns with rank 0's final weights written and the group it started destroyed (a process
# that exited with its gloo group alive while rank 0 still saved died with SIGABRT once in CI).
import pathlib, torch.distributed as dist
assert not dist.is_initialized(), "train left its process group alive"
assert (pathlib.Path(sys.argv[2]) / "final" / "model.safetensors").exists(), "returned before rank 0 saved"
""" % {**TINY, "layout": "compact"}  # no dropout: 3DDA's language layers draw their masks per process


@pytest.mark.parametrize("compile_mode", ["eager", pytest.param("compiled", marks=pytest.mark.slow)])
def test_ddp_two_processes_equal_one(h5data, tmp_path, compile_mode):
    """Two gloo processes learn the weights of one eager process with the same global batch. Compiled, the
    step is one graph with the gradients' all-reduce after it (dynamo's DDP graph splitting off): with the
    splitting, a compiled step of two processes cost twice a single process's on the desk."""
    script = tmp_path / "ddp.py"
    script.write_text(_DDP)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(script), str(h5data), str(tmp_path / "one"), "eager"], env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        str(script), str(h5data), str(tmp_path / "two"), compile_mode], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    a = load_file(str(tmp_path / "one" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "two" / "final" / "model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("args,problem", [(["--preset", "huge"], "unknown recipe"),
                                          (["--components", "lseg"], "needs --backbone-weights"),
                                          (["--set", "observations=all"], "observations must be"),
                                          (["--set", "policy.proprio=full"], "proprio must be"),
                                          (["--set", "augment=flip"], "augment must be"),
                                          (["--set", "lr_schedule=step"], "lr_schedule must be"),
                                          (["--set", "warmup_steps=1000", "--steps", "10"], "warmup_steps must be"),
                                          (["--set", "memory_cache_gb=-1"], "memory_cache_gb must be"),
                                          (["--set", "policy.rotary_scale=0"], "rotary_scale must be"),
                                          (["--set", "policy.token_stride=2"], "token_stride must be"),
                                          (["--set", "policy.backbone=vit"], "backbone must be one of"),
                                          (["--set", "policy.backbone=lseg"], "the lseg backbone is the lseg component"),
                                          (["--set", "policy.backbone=clip_rn50", "--set", "policy.token_stride=4"], "needs the 'cnn' or 'patch'"),
                                          (["--set", "policy.value_position=absolute"], "value_position must be"),
                                          (["--set", "instructions=any"], "instructions must be one of"),
                                          (["--set", "noise_draws=0"], "noise_draws must be"),
                                          (["--set", "instruction_noise=-1"], "instruction_noise must be in"),
                                          (["--set", "policy.fps_factor=0"], "fps_factor must be"),
                                          (["--set", "policy.patch_inputs=xyz"], "patch_inputs must be one of"),
                                          (["--set", "policy.backbone=cnn", "--set", "policy.patch_inputs=rgb-xyz"], "needs the 'patch' backbone"),
                                          (["--set", "policy.fps_update=once"], "fps_update must be one of"),
                                          (["--set", "learning_rate=1"], "unknown field 'learning_rate'"),
                                          (["--set", "policy.hands=2"], "unknown field 'policy.hands'"),
                                          (["--set", "lr"], "give field=value"),
                                          (["--set", "lr=fast"], "lr='fast': not a valid float"),
                                          (["--set", "policy.text_dim=8"], "policy.text_dim cannot be set"),
                                          (["--set", "vae=x"], "vae cannot be set: give --vae"),
                                          (["--config", "{missing}"], "cannot read the config file")])
def test_cli_bad_input(h5data, tmp_path, args, problem):
    """In process (a subprocess per case cost 4 s of imports); test_cli_unprocessed_data below runs
    the real command line once."""
    import torch
    from typer.testing import CliRunner

    from el3dd_cli.main import app

    threads = torch.get_num_threads()
    args = [a.replace("{missing}", str(tmp_path / "missing.json")) for a in args]
    try:
        res = CliRunner().invoke(app, ["train-ldm", str(h5data), "--out", str(tmp_path / "r"), *args])
    finally:
        torch.set_num_threads(threads)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 1 and len(lines) == 1 and problem in lines[0], res.output
    assert not (tmp_path / "r" / "final").exists()


def test_cli_unprocessed_data(tmp_path):
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "train-ldm", str(tmp_path), "--out", str(tmp_path / "r"),
                        "--steps", "1"], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1 and "not a preprocessed" in lines[0] and str(tmp_path) in lines[0]


def test_trained_policy_predicts_from_a_desk_observation(h5data, tmp_path, desk):
    import numpy as np

    from el3dd_core.policy.inference import Policy

    train(h5data, tmp_path / "p", _cfg(steps=2, val_every=0), policy_config=PolicyConfig(**TINY))
    policy = Policy.from_pretrained(tmp_path / "p" / "final")
    obs = desk.reset()
    obs = desk.get_obs(("static", "gripper"))
    out = policy.predict(obs, "open the drawer", torch.Generator().manual_seed(0))
    assert out["xyz"].shape == (19, 3) and out["euler"].shape == (19, 3) and out["quat_xyzw"].shape == (19, 4)
    assert set(np.unique(out["gripper"])) <= {-1.0, 1.0} and np.all(np.isfinite(out["xyz"]))
    # Without stored camera parameters the CALVIN/desk defaults give the same points, so the same plan.
    bare = {k: v for k, v in obs.items() if k != "cameras"}
    again = policy.predict(bare, "open the drawer", torch.Generator().manual_seed(0))
    np.testing.assert_allclose(again["xyz"], out["xyz"], atol=1e-5)
    with pytest.raises(ValueError, match="lacks the gripper camera"):
        policy.predict({**obs, "rgb_obs": {"rgb_static": obs["rgb_obs"]["rgb_static"]}}, "open the drawer")


def test_ema_ramps_up_its_decay_and_forgets_the_initial_weights(h5data, tmp_path):
    """Each step's EMA is decay * previous + (1 - decay) * weights, with the decay of ema_decay_at."""
    assert ema_decay_at(0.999, 0) == 0.1 and ema_decay_at(0.999, 1) == 2 / 11 and ema_decay_at(0.999, 10**5) == 0.999
    train(h5data, tmp_path / "e", _cfg(steps=3, checkpoint_every=1, val_every=0, ema_decay=0.99),
          policy_config=PolicyConfig(**TINY))
    ck = [tmp_path / "e" / "checkpoints" / f"step_{k:08d}" for k in (1, 2, 3)]
    for k in (1, 2):  # the update after optimizer step k (0-based) gives checkpoint k + 1
        prev, ema = load_file(str(ck[k - 1] / "ema.safetensors")), load_file(str(ck[k] / "ema.safetensors"))
        weights, d = load_file(str(ck[k] / "model.safetensors")), ema_decay_at(0.99, k)
        for n in ema:
            torch.testing.assert_close(ema[n], d * prev[n] + (1 - d) * weights[n], atol=1e-6, rtol=1e-5)
    first, w1 = load_file(str(ck[0] / "ema.safetensors")), load_file(str(ck[0] / "model.safetensors"))
    moved = [n for n in first if not torch.equal(first[n], w1[n])]
    assert moved  # 10 % of the initial weights are left after one step, not 99 %
    for n in moved:
        assert (first[n] - w1[n]).abs().max() < 0.2 * (w1[n].abs().max() + 1e-3)


def test_memory_cache_trains_the_same_weights(h5data, tmp_path):
    """The cache changes the speed only: a run with it (resumed with another budget) equals one without."""
    train(h5data, tmp_path / "disk", _cfg(val_every=0), policy_config=PolicyConfig(**TINY))
    train(h5data, tmp_path / "ram", _cfg(steps=2, val_every=0, memory_cache_gb=1), policy_config=PolicyConfig(**TINY))
    train(h5data, tmp_path / "ram", _cfg(val_every=0, memory_cache_gb=0.001), resume=True, policy_config=PolicyConfig(**TINY))
    a = load_file(str(tmp_path / "disk" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "ram" / "final" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_is_bit_exact_with_augmentation(h5data, tmp_path):
    _resumed_equals_uninterrupted(h5data, tmp_path, augment="rescale", val_every=0)


def test_augmentation_trains_the_same_weights_with_the_memory_cache(h5data, tmp_path):
    """The cache keeps frames as observed and the rescale is drawn afterwards, so an augmented run
    with the cache is the run without it, bit for bit (and resumes the same)."""
    cached = _resumed_equals_uninterrupted(h5data, tmp_path / "cached", augment="rescale", val_every=0, memory_cache_gb=1)
    plain = train(h5data, tmp_path / "plain", _cfg(augment="rescale", val_every=0), policy_config=PolicyConfig(**TINY))
    b = load_file(str(tmp_path / "plain" / "final" / "model.safetensors"))
    assert plain["step"] == 4
    for k in cached:
        assert torch.equal(cached[k], b[k]), k


def test_frame_observations_give_every_frame_a_sample(h5data):
    import json

    import numpy as np

    from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset

    meta = json.loads((h5data / "meta.json").read_text())
    keyed = EpisodeDataset(h5data, DatasetConfig())
    every = EpisodeDataset(h5data, DatasetConfig(observations="frames"))
    starts = {(f, s) for f, s, _ in keyed.index}
    assert starts <= {(f, s) for f, s, _ in every.index} and len(every) > 2 * len(keyed)
    # every frame before a segment's last keypose is observed once, aimed at the next keypose
    assert len({(f, s) for f, s, _ in every.index}) == len(every) and all(s < e for _, s, e in every.index)
    fi, s, e = next(x for x in every.index if (x[0], x[1]) not in starts)
    sample = every[every.index.index((fi, s, e))]
    assert sample["frame"] == s and sample["next_keypose"] == e and sample["trajectory"].shape == (19, 9)
    # off-keypose targets are computed on the fly; they agree with the ones preprocess stores
    from el3dd_core.geometry.trajectory import sample_targets

    f0, s0, e0 = keyed.index[0]
    small = every.reader.small(f0)
    fresh = sample_targets(small["robot_obs"], s0, e0, 20, small["actions"], every.target_source)
    np.testing.assert_allclose(fresh["trajectory"], keyed[0]["trajectory"].numpy(), atol=1e-5)
    assert meta["files"]
    with pytest.raises(ValueError, match="observations"):
        TrainConfig(observations="everything")


def test_compiled_inference_matches_eager(tiny_policy, desk):
    """``inference="compiled"`` (torch.compile of the denoiser) plans what eager plans."""
    import numpy as np

    from el3dd_core.policy.inference import Policy

    desk.reset()
    obs = desk.get_obs(("static", "gripper"))
    eager = Policy.from_pretrained(tiny_policy / "final")
    compiled = Policy.from_pretrained(tiny_policy / "final", inference="compiled")
    a = eager.predict(obs, "open the drawer", torch.Generator().manual_seed(0))
    b = compiled.predict(obs, "open the drawer", torch.Generator().manual_seed(0))
    np.testing.assert_allclose(a["xyz"], b["xyz"], atol=1e-4)
    with pytest.raises(ValueError, match="inference must be"):
        Policy.from_pretrained(tiny_policy / "final", inference="fast")


def test_resume_refuses_another_policy_config(h5data, tmp_path):
    """A run resumed under another config (another preset, or a default that changed since it started,
    like the latent schedule once did) would silently train the weights under new rules: refused."""
    import json

    train(h5data, tmp_path / "r", _cfg(steps=2), policy_config=PolicyConfig(**TINY))
    cfg_path = tmp_path / "r" / "checkpoints" / "step_00000002" / "config.json"
    saved = json.loads(cfg_path.read_text())
    saved["inference_steps"] = 4
    cfg_path.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="inference_steps: 4 != 5"):
        train(h5data, tmp_path / "r", _cfg(steps=4), resume=True, policy_config=PolicyConfig(**TINY))


def test_resume_refuses_other_training_options_but_not_a_longer_run(h5data, tmp_path):
    """Resuming a keypose run with --observations frames continued the weights on another sample stream
    without a word (train_config.json kept the old value): refused, naming the field."""
    train(h5data, tmp_path / "r", _cfg(steps=2), policy_config=PolicyConfig(**TINY))
    with pytest.raises(ValueError, match="observations: 'keyposes' != 'frames'"):
        train(h5data, tmp_path / "r", _cfg(steps=4, observations="frames"), resume=True, policy_config=PolicyConfig(**TINY))
    with pytest.raises(ValueError, match="batch_size"):
        train(h5data, tmp_path / "r", _cfg(steps=4, batch_size=2), resume=True, policy_config=PolicyConfig(**TINY))
    train(h5data, tmp_path / "r", _cfg(steps=4, val_every=2), resume=True, policy_config=PolicyConfig(**TINY))  # more steps: fine
    assert (tmp_path / "r" / "checkpoints" / "step_00000004").exists()


def test_learning_rate_schedules():
    const = TrainConfig(steps=100, lr=1e-3, warmup_steps=10)
    assert learning_rate(const, 0) == pytest.approx(1e-4) and learning_rate(const, 9) == 1e-3 == learning_rate(const, 99)
    cos = TrainConfig(steps=100, lr=1e-3, lr_schedule="cosine", warmup_steps=10)
    rates = [learning_rate(cos, k) for k in range(100)]
    assert rates[9] == pytest.approx(1e-3) and rates[55] == pytest.approx(5e-4)
    assert all(a >= b for a, b in zip(rates[9:], rates[10:])) and rates[-1] < 1e-6
    assert learning_rate(TrainConfig(steps=5, lr=2e-4), 3) == 2e-4  # the reference: constant, no warmup
    with pytest.raises(ValueError, match="lr must be > 0"):
        TrainConfig(lr=0)


def test_unfinished_cosine_schedule_is_noted():
    cos = TrainConfig(steps=100, lr=1e-3, lr_schedule="cosine", warmup_steps=10)
    note = unfinished_schedule(cos, 55)
    assert "step 55 of 100" in note and "rate 0.0005" in note and "--steps" in note
    assert unfinished_schedule(cos, 100) is None  # the schedule ran to its end
    assert unfinished_schedule(TrainConfig(steps=100, lr=1e-3), 55) is None  # a constant rate has no end to miss


def test_cli_notes_a_cosine_schedule_the_clock_stopped(h5data, tmp_path):
    """What the note catches: a budgeted cosine run with more --steps than the clock allows ends at a high rate."""
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "train-ldm", str(h5data), "--out", str(tmp_path / "r"),
                        "--steps", "50", "--set", "lr_schedule=cosine", "--max-minutes", "0.0001",
                        "--set", "val_every=0", "--set", "checkpoint_every=0"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "the clock stopped the cosine schedule at step 1 of 50" in " ".join(r.stderr.split())


def test_cosine_run_resumes_on_its_curve_and_logs_the_rate(h5data, tmp_path):
    cfg = _cfg(lr_schedule="cosine", warmup_steps=2, val_every=0, checkpoint_every=0)
    rates = []
    train(h5data, tmp_path / "full", cfg, policy_config=PolicyConfig(**TINY), on_step=lambda step, log: rates.append(log["lr"]))
    assert rates == [learning_rate(cfg, k) for k in range(4)]
    assert rates[0] == pytest.approx(cfg.lr / 2) and rates[1] == rates[2] == cfg.lr > rates[3]

    def interrupt(step, log):
        if step == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(h5data, tmp_path / "part", cfg, policy_config=PolicyConfig(**TINY), on_step=interrupt)
    train(h5data, tmp_path / "part", cfg, resume=True, policy_config=PolicyConfig(**TINY))
    a = load_file(str(tmp_path / "full" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "final" / "model.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_mixed_observations_draw_interval_starts_half_the_time(h5data):
    """"mixed": every frame once and each interval start once per frame of its interval, so about
    half the draws are starts; a start shared by many samples is read and cached once."""
    from collections import Counter

    from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset

    keyed = EpisodeDataset(h5data, DatasetConfig())
    every = EpisodeDataset(h5data, DatasetConfig(observations="frames"))
    mixed = EpisodeDataset(h5data, DatasetConfig(observations="mixed", memory_cache_gb=1))
    assert len(mixed) == 2 * len(every) and set(mixed.index) == set(every.index)
    counts = Counter(mixed.index)
    for f, s, e in keyed.index:
        assert counts[(f, s, e)] == e - s + 1
    assert all(counts[x] == 1 for x in every.index if x not in set(keyed.index))
    assert sum(counts[x] for x in keyed.index) > len(mixed) / 2
    first = mixed.index[0]
    copies = [i for i, x in enumerate(mixed.index) if x == first]
    assert len(copies) > 1
    a = mixed[copies[0]]
    assert mixed.memory_cached[0] == 1
    b = mixed[copies[-1]]
    assert mixed.memory_cached[0] == 1  # the second copy came from the cache, not a second entry
    assert torch.equal(a["pcd"], b["pcd"]) and torch.equal(a["trajectory"], b["trajectory"])
    assert a["frame"] == b["frame"] == first[1]
    assert TrainConfig(observations="mixed").observations == "mixed"
    with pytest.raises(ValueError, match="keyposes, frames, mixed"):
        TrainConfig(observations="all")


def test_paraphrase_runs_resume_exactly_and_refuse_a_run_started_without_them(h5data, tmp_path):
    """A draw's sentence depends on (seed, index, step) alone, so a resumed paraphrase run equals the
    uninterrupted one; a run started before the option (its train_config.json has no field) drew the
    recorded sentences, so resuming it with paraphrases is refused."""
    import json

    cfg = dict(instructions="paraphrases", val_every=0)
    a = _resumed_equals_uninterrupted(h5data, tmp_path, **cfg)
    train(h5data, tmp_path / "rec", _cfg(val_every=0), policy_config=PolicyConfig(**TINY))
    recorded = load_file(str(tmp_path / "rec" / "final" / "model.safetensors"))
    assert any(not torch.equal(a[k], recorded[k]) for k in a)  # the sentences did change what it learnt
    path = tmp_path / "part" / "train_config.json"
    old = json.loads(path.read_text())
    del old["train"]["instructions"]
    path.write_text(json.dumps(old))
    with pytest.raises(ValueError, match="instructions: 'recorded' != 'paraphrases'"):
        train(h5data, tmp_path / "part", _cfg(steps=6, **cfg), resume=True, policy_config=PolicyConfig(**TINY))


def test_noise_draw_runs_resume_exactly_and_refuse_other_draws(h5data, tmp_path):
    """``noise_draws`` draws its noise from (seed, step) like the rest of a batch, so a resumed run
    equals the uninterrupted one; it changes what a step learns, so a run started with one count
    (or before the field, which counts as 1) refuses to resume with another."""
    import json

    a = _resumed_equals_uninterrupted(h5data, tmp_path, noise_draws=3, val_every=0)
    train(h5data, tmp_path / "one", _cfg(val_every=0), policy_config=PolicyConfig(**TINY))
    one = load_file(str(tmp_path / "one" / "final" / "model.safetensors"))
    assert any(not torch.equal(a[k], one[k]) for k in a)
    with pytest.raises(ValueError, match="noise_draws: 3 != 2"):
        train(h5data, tmp_path / "part", _cfg(steps=6, noise_draws=2, val_every=0), resume=True,
              policy_config=PolicyConfig(**TINY))
    path = tmp_path / "one" / "train_config.json"
    old = json.loads(path.read_text())
    del old["train"]["noise_draws"]
    path.write_text(json.dumps(old))
    with pytest.raises(ValueError, match="noise_draws: 1 != 3"):
        train(h5data, tmp_path / "one", _cfg(steps=6, noise_draws=3, val_every=0), resume=True,
              policy_config=PolicyConfig(**TINY))
    train(h5data, tmp_path / "one", _cfg(steps=6, val_every=0), resume=True, policy_config=PolicyConfig(**TINY))
    with pytest.raises(ValueError, match="noise_draws must be >= 1"):
        TrainConfig(noise_draws=0)
    path.write_text(json.dumps({"data": "elsewhere"}))  # not a run config: one line naming it, no KeyError
    with pytest.raises(ValueError, match=r"train_config.json: not a train-ldm run config \(KeyError"):
        train(h5data, tmp_path / "one", _cfg(steps=8, val_every=0), resume=True, policy_config=PolicyConfig(**TINY))


def test_instruction_noise_runs_resume_exactly_and_refuse_other_noise(h5data, tmp_path):
    """The instruction noise is drawn from (seed, step), so a resumed run equals the uninterrupted one;
    it changes what a step learns, so a run started with another amount (or before the field, which
    counts as 0) refuses to resume with it."""
    import json

    a = _resumed_equals_uninterrupted(h5data, tmp_path, instruction_noise=0.4, val_every=0)
    train(h5data, tmp_path / "none", _cfg(val_every=0), policy_config=PolicyConfig(**TINY))
    none = load_file(str(tmp_path / "none" / "final" / "model.safetensors"))
    assert any(not torch.equal(a[k], none[k]) for k in a)
    with pytest.raises(ValueError, match="instruction_noise: 0.4 != 0.2"):
        train(h5data, tmp_path / "part", _cfg(steps=6, instruction_noise=0.2, val_every=0), resume=True,
              policy_config=PolicyConfig(**TINY))
    path = tmp_path / "none" / "train_config.json"
    old = json.loads(path.read_text())
    del old["train"]["instruction_noise"]
    path.write_text(json.dumps(old))
    with pytest.raises(ValueError, match="instruction_noise: 0.0 != 0.4"):
        train(h5data, tmp_path / "none", _cfg(steps=6, instruction_noise=0.4, val_every=0), resume=True,
              policy_config=PolicyConfig(**TINY))
    for bad in (-0.1, 3.0):
        with pytest.raises(ValueError, match="instruction_noise must be in"):
            TrainConfig(instruction_noise=bad)


def test_instruction_noise_has_the_asked_relative_norm_and_splits_across_ranks():
    from el3dd_core.training.train_policy import add_instruction_noise, rank_slices

    g = torch.Generator().manual_seed(0)
    text = torch.randn(64, 1, 384, generator=g)
    tokens = torch.randn(64, 5, 16, generator=g)
    batch = {"text_a": text.clone(), "text_t": tokens.clone()}
    add_instruction_noise(batch, ("text_a", "text_a", "text_t", None), 0.4, (3, 7), slice(0, 64), 64)
    rel = (batch["text_a"] - text).norm(dim=-1) / text.norm(dim=-1)
    assert abs(float(rel.mean()) - 0.4) < 0.01  # a key named twice is perturbed once, not twice
    rel_tokens = (batch["text_t"] - tokens).norm(dim=-1) / tokens.norm(dim=-1)
    assert rel_tokens.shape == (64, 5) and abs(float(rel_tokens.mean()) - 0.4) < 0.05
    again = {"text_a": text.clone()}
    add_instruction_noise(again, ("text_a",), 0.4, (3, 7), slice(0, 64), 64)
    assert torch.equal(again["text_a"], batch["text_a"])  # one stream per (seed, step)
    other = {"text_a": text.clone()}
    add_instruction_noise(other, ("text_a",), 0.4, (3, 8), slice(0, 64), 64)
    assert not torch.equal(other["text_a"], batch["text_a"])
    for rank in range(2):  # each rank perturbs its rows of the global batch as one process would
        sl, _ = rank_slices(rank, 32, 1)
        part = {"text_a": text[sl].clone()}
        add_instruction_noise(part, ("text_a",), 0.4, (3, 7), sl, 64)
        assert torch.equal(part["text_a"], again["text_a"][sl])


def test_rank_slices_of_noise_draws_average_to_the_global_batch(h5data):
    """Under torchrun each rank takes ``rank_slices`` of the global batch and its K noise draws per
    observation, and DistributedDataParallel averages the ranks' gradients: that average must be the
    global batch's gradient. (The torchrun test runs K = 1: with K = 2 its 3 AdamW steps turned a
    rounding-level difference of one near-zero gradient into an lr-sized step, as in policy.md.)"""
    import json

    from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
    from el3dd_core.policy.modeling import DiffuserActor
    from el3dd_core.training.train_policy import _collate, rank_slices

    meta = json.loads((h5data / "meta.json").read_text())
    emb = meta["embeddings"][0]
    ds = EpisodeDataset(h5data, DatasetConfig(embeddings=(emb,)))
    cfg = PolicyConfig(**{**TINY, "layout": "compact"})  # no dropout: the slices' masks would differ from the batch's
    cfg.text_dim = int(ds[0][f"text_{emb}"].shape[-1])
    torch.manual_seed(0)
    m = DiffuserActor(cfg).train()
    for p in m.parameters():  # AdaLN starts at zero: perturb it so that every input matters
        p.data.add_(torch.randn_like(p) * 0.05)
    idx = torch.tensor([0, 1, 2, 3, 1, 0])
    noise = m.draw_noise(6, torch.Generator().manual_seed(1), draws=3)

    def grads(b, n):
        m.zero_grad()
        m.compute_loss(b, f"text_{emb}", noise=n)["loss"].backward()
        return [p.grad.clone() for p in m.parameters() if p.grad is not None]

    full = grads(_collate(ds, idx), noise)
    parts = []
    for rank in range(3):
        sl, nsl = rank_slices(rank, 2, 3)
        parts.append(grads(_collate(ds, idx[sl]), tuple(x[nsl] for x in noise)))
    for i, g in enumerate(full):
        torch.testing.assert_close(g, sum(p[i] for p in parts) / 3, atol=2e-6, rtol=1e-4)


def test_compiled_training_matches_eager(h5data, tmp_path):
    """``compile="compiled"`` (torch.compile of the training step) learns what eager learns, to rounding,
    and a run resumes in either mode. Without dropout: compiled code draws its dropout masks from its own
    generator, so 3DDA's blocks train the same in distribution only."""
    from torch._dynamo.utils import counters

    TINY = {**globals()["TINY"], "layout": "compact"}
    eager = train(h5data, tmp_path / "eager", _cfg(steps=3, val_every=0), policy_config=PolicyConfig(**TINY))
    counters.clear()
    train(h5data, tmp_path / "compiled", _cfg(steps=2, val_every=0, compile="compiled"), policy_config=PolicyConfig(**TINY))
    assert counters["stats"]["unique_graphs"] > 0  # it did compile
    compiled = train(h5data, tmp_path / "compiled", _cfg(steps=3, val_every=0), resume=True, policy_config=PolicyConfig(**TINY))
    assert eager["step"] == compiled["step"] == 3
    a = load_file(str(tmp_path / "eager" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "compiled" / "final" / "model.safetensors"))
    assert set(a) == set(b)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    start = load_file(str(tmp_path / "compiled" / "checkpoints" / "step_00000002" / "model.safetensors"))
    assert any(not torch.equal(start[k], b[k]) for k in b)  # the resumed step moved the weights
    with pytest.raises(ValueError, match="compile must be"):
        TrainConfig(compile="fast")


def test_samples_resized_to_the_model_equal_the_policy_resizing_a_batch(h5data):
    """``model_image_size`` resizes each sample as ``prepare_inputs`` resizes a batch, bit for bit, and
    the memory cache then keeps the smaller frames."""
    from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset
    from el3dd_core.policy.modeling import DiffuserActor
    from el3dd_core.training.train_policy import _collate

    full = EpisodeDataset(h5data, DatasetConfig(memory_cache_gb=1))
    small = EpisodeDataset(h5data, DatasetConfig(memory_cache_gb=1, model_image_size=TINY["image_size"]))
    idx = list(range(0, len(full), max(1, len(full) // 5)))[:5]
    a, b = _collate(full, idx), _collate(small, idx)
    assert b["rgb"].shape[-1] == b["pcd"].shape[-1] == TINY["image_size"] < a["rgb"].shape[-1]
    model = DiffuserActor(PolicyConfig(**TINY, text_dim=4))
    grip, text = a["curr_gripper"], torch.zeros(len(idx), 4)
    ia, ib = model.prepare_inputs(a["pcd"], grip, text, rgb=a["rgb"]), model.prepare_inputs(b["pcd"], grip, text, rgb=b["rgb"])
    assert torch.equal(ia["rgb"], ib["rgb"]) and torch.equal(ia["pcd"], ib["pcd"])
    (nf, bytes_full), (ns, bytes_small) = full.memory_cached, small.memory_cached
    assert nf == ns == len(idx) and bytes_small * (a["rgb"].shape[-1] / TINY["image_size"]) ** 2 == pytest.approx(bytes_full)
    with pytest.raises(ValueError, match="model_image_size"):
        DatasetConfig(model_image_size=0)


def test_validation_builds_no_autograd_graph(h5data, tmp_path, monkeypatch):
    """Bug: a helper put between ``validate`` and its ``torch.no_grad`` decorator made validation
    sample with autograd on (same numbers, a graph per denoising step). It must sample without one."""
    from el3dd_core.policy.modeling import DiffuserActor

    seen = []
    real = DiffuserActor.sample

    def spy(self, *a, **kw):
        seen.append(torch.is_grad_enabled())
        return real(self, *a, **kw)

    monkeypatch.setattr(DiffuserActor, "sample", spy)
    train(h5data, tmp_path / "run", _cfg(steps=2, val_every=2, val_fraction=0.5), policy_config=PolicyConfig(**TINY))
    assert seen and not any(seen)


def test_resume_is_bit_exact_with_3ddas_decay_exemption(h5data, tmp_path):
    """Two param groups (3DDA's: biases without decay): the optimizer state is saved and restored by
    name in the optimizer's own order, so the resume still equals the uninterrupted run."""
    _resumed_equals_uninterrupted(h5data, tmp_path, weight_decay_exempt="biases", val_every=0)


def test_3ddas_decay_exemption_leaves_exactly_the_biases_undecayed():
    from el3dd_core.policy.modeling import DiffuserActor
    from el3dd_core.training.checkpoint import make_optimizer

    model = DiffuserActor(PolicyConfig(**TINY))
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    opt = make_optimizer(named, 1e-3, 0.5, "biases")
    decayed, exempt = opt.param_groups
    assert decayed["weight_decay"] == 0.5 and exempt["weight_decay"] == 0.0
    names = {id(p): n for n, p in named}
    assert {names[id(p)] for p in exempt["params"]} == {n for n, _ in named if "bias" in n}
    assert any(n.endswith("norm.weight") for n in (names[id(p)] for p in decayed["params"]))  # as in 3DDA
    from el3dd_core.recipes import recipe

    assert recipe("3dda-calvin").train_config().weight_decay_exempt == "biases" and _cfg().weight_decay_exempt == "none"
    with pytest.raises(ValueError, match="weight_decay_exempt must be one of"):
        _cfg(weight_decay_exempt="norms")
