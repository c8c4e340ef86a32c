import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from el3dd_core.data.calvin_split import DataError
from el3dd_core.data.dataset import DatasetConfig, EpisodeDataset, lift_depth
from el3dd_core.data.preprocess import PreprocessConfig, preprocess
from el3dd_core.sim import cameras as C


@pytest.fixture(scope="module")
def processed(desk_data, tmp_path_factory, tiny_clip_name):
    from el3dd_core.encoders.text import ClipTextEncoder, load_sbert

    src = desk_data[0]
    dst = tmp_path_factory.mktemp("pre")
    encs = (load_sbert("minilm"), ClipTextEncoder(tiny_clip_name, None))
    meta = preprocess(src, dst, PreprocessConfig(), text_encoders=encs)
    return src, dst, meta


def test_schema(processed):
    src, dst, meta = processed
    assert meta["segments"] == len(meta["files"]) >= 1 and meta["schema_version"] == 1
    with h5py.File(dst / meta["files"][0], "r") as h:
        t = h["rgb_static"].shape[0]
        assert h["rgb_static"].dtype == np.uint8 and h["rgb_static"].chunks == (1, 200, 200, 3)
        assert h["rgb_static"].compression == "lzf"
        assert h["rgb_gripper"].shape == (t, 84, 84, 3) and h["depth_static"].shape == (t, 200, 200)
        assert h["T_world_cam_gripper"].shape == (t, 4, 4) and h["intrinsics_static"].shape == (t, 3, 3)
        assert h["robot_obs"].shape == (t, 15) and h["actions"].shape == (t, 7)
        ids = h["frame_ids"][:]
        assert h.attrs["task"] and h.attrs["instruction"] and h.attrs["scene"] == "desk"
        k = h["keyposes"][:]
        assert k[-1] == t - 1
        with np.load(src / f"episode_{ids[3]:07d}.npz") as z:  # the frames are the source frames
            np.testing.assert_array_equal(h["rgb_static"][3], z["rgb_static"])
            np.testing.assert_array_equal(h["robot_obs"][3], z["robot_obs"])
            np.testing.assert_allclose(h["T_world_cam_gripper"][3], C.gripper_pose(z["robot_obs"]))
    assert (dst / "instructions.json").exists()
    lo, hi = np.array(meta["position_bounds"]["min"]), np.array(meta["position_bounds"]["max"])
    assert np.all(lo < 0) and np.all(hi > 0)


def test_dataset_samples(processed):
    _, dst, meta = processed
    names = tuple(meta["embeddings"])
    ds = EpisodeDataset(dst, DatasetConfig(embeddings=names))
    s = ds[0]
    assert s["rgb"].shape == (2, 3, 160, 160) and s["pcd"].shape == (2, 3, 160, 160)
    assert s["trajectory"].shape == (19, 9) and s["trajectory_open"].shape == (19, 1) and s["curr_gripper"].shape == (1, 11)
    assert s[f"text_{names[0]}"].shape == (384,)
    assert s[f"text_{names[1]}"].shape == (77, 32) and s[f"text_{names[1]}_mask"].sum() >= 3
    # Points lie in the workspace (static camera sees the table at z ~ 0.44).
    z = s["pcd"][0, 2]
    assert 0.3 < float(z.median()) < 0.7
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2)
    batch = next(iter(loader))
    assert batch["rgb"].shape[0] == min(4, len(ds)) and len(batch["instruction"]) == batch["rgb"].shape[0]


def test_rescale_augmentation_keeps_shapes_and_pairs_rgb_with_points(processed):
    _, dst, _ = processed
    ds = EpisodeDataset(dst, DatasetConfig(augment="rescale", rescale_range=(1.2, 1.2)))
    plain = EpisodeDataset(dst, DatasetConfig())
    a, b = ds[0], plain[0]
    assert a["rgb"].shape == b["rgb"].shape and not torch.equal(a["rgb"], b["rgb"])
    torch.testing.assert_close(a["trajectory"], b["trajectory"])


def test_lift_depth_matches_numpy_backprojection():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 2.0, (200, 200))
    T = C.STATIC_T_WORLD_CAM
    ref = C.backproject(depth, C.STATIC, T)
    got = lift_depth(torch.from_numpy(depth)[None], torch.from_numpy(C.STATIC.intrinsics)[None], torch.from_numpy(T)[None])
    np.testing.assert_allclose(got[0].permute(1, 2, 0).numpy(), ref, atol=1e-9)


def test_resume_does_not_redo_finished_files(processed, tiny_clip_name):
    src, dst, meta = processed
    f = dst / meta["files"][0]
    before = f.stat().st_mtime_ns
    again = preprocess(src, dst, PreprocessConfig())
    assert f.stat().st_mtime_ns == before and again["segments"] == meta["segments"]


def _copy_split(src, tmp_path):
    dst = tmp_path / "split"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".episodes"))
    return dst


def _first_frame(split):
    return int(np.load(split / "ep_start_end_ids.npy")[0, 0])


def _corrupt(kind, split):
    f = split / f"episode_{_first_frame(split):07d}.npz"
    if kind == "truncated":
        f.write_bytes(f.read_bytes()[:500])
    elif kind == "missing_keys":
        with np.load(f) as z:
            d = {k: z[k] for k in z.files if k != "robot_obs"}
        np.savez(f, **d)
    elif kind == "wrong_shape":
        with np.load(f) as z:
            d = dict(z)
        d["rgb_static"] = d["rgb_static"][:100]
        np.savez(f, **d)
    elif kind == "nan_depth":
        with np.load(f) as z:
            d = dict(z)
        d["depth_static"][5, 5] = np.nan
        np.savez(f, **d)
    elif kind == "missing_frame":
        f.unlink()
    elif kind == "unknown_task":
        p = split / "lang_annotations" / "auto_lang_ann.npy"
        a = np.load(p, allow_pickle=True).item()
        a["language"]["task"][0] = "juggle_blocks"
        np.save(p, a, allow_pickle=True)
    return f


@pytest.mark.parametrize("kind,problem", [("truncated", "corrupt or truncated"), ("missing_keys", "missing keys robot_obs"),
                                          ("wrong_shape", "rgb_static has shape"), ("nan_depth", "depth_static holds NaN"),
                                          ("missing_frame", "missing frame"), ("unknown_task", "unknown task 'juggle_blocks'")])
def test_bad_data_is_named(desk_data, tmp_path, kind, problem):
    split = _copy_split(desk_data[0], tmp_path)
    f = _corrupt(kind, split)
    with pytest.raises(DataError, match=problem) as e:
        preprocess(split, tmp_path / "out", PreprocessConfig())
    assert str(f.name if kind != "unknown_task" else "auto_lang_ann.npy") in str(e.value)
    meta = preprocess(split, tmp_path / "out2", PreprocessConfig(skip_bad=True))
    assert len(meta["bad_segments"]) == 1 and problem.split("'")[0] in meta["bad_segments"][0]["problem"]
    assert not list((tmp_path / "out").rglob("*.tmp*"))  # no half-written file left behind


def test_cli_errors_are_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "preprocess", str(tmp_path / "nope"), "--out", str(tmp_path / "o"),
                        "--text-encoders", "none"], capture_output=True, text=True)
    assert r.returncode == 1 and len(r.stderr.strip().splitlines()) == 1 and "no such folder" in r.stderr
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "preprocess", str(tmp_path), "--out", str(tmp_path / "o"),
                        "--text-encoders", "bert"], capture_output=True, text=True)
    assert r.returncode == 1 and "unknown encoder" in r.stderr


def test_dataset_refuses_unprocessed_folder(tmp_path):
    with pytest.raises(DataError, match="not a preprocessed"):
        EpisodeDataset(tmp_path)


def test_precomputed_targets_equal_recomputed(processed):
    _, dst, _ = processed
    stored = EpisodeDataset(dst, DatasetConfig())
    other = EpisodeDataset(dst, DatasetConfig(num_poses=12))  # not stored: computed on the fly
    assert other[0]["trajectory"].shape == (11, 9)
    from el3dd_core.geometry.trajectory import sample_targets

    fi, s, e = stored.index[1]
    with h5py.File(dst / stored.files[fi], "r") as h:
        assert h["targets"].attrs["source"] == "actions"
        ref = sample_targets(h["robot_obs"][:], s, e, 20, h["actions"][:], "actions")
        states = sample_targets(h["robot_obs"][:], s, e, 20)
    torch.testing.assert_close(stored[1]["trajectory"], torch.from_numpy(ref["trajectory"]).float())
    # the commanded poses lead the observed ones: the two sources differ
    assert np.abs(ref["abs_xyz"] - states["abs_xyz"]).max() > 1e-3


def test_state_targets_are_3dda_and_settings_do_not_mix(processed, tmp_path):
    """``--targets states`` resamples the observed TCP poses (3DDA); resuming into a folder with
    the other setting is refused instead of mixing the two."""
    src, dst, _ = processed
    from el3dd_core.geometry.trajectory import sample_targets

    out = tmp_path / "states"
    meta = preprocess(src, out, PreprocessConfig(targets="states"))
    assert meta["targets"] == "states"
    ds = EpisodeDataset(out, DatasetConfig())
    fi, s, e = ds.index[1]
    with h5py.File(out / ds.files[fi], "r") as h:
        ref = sample_targets(h["robot_obs"][:], s, e, 20)
    torch.testing.assert_close(ds[1]["trajectory"], torch.from_numpy(ref["trajectory"]).float())
    with pytest.raises(DataError, match="--targets states"):
        preprocess(src, out, PreprocessConfig(targets="actions"))
    _rejected(src, tmp_path, "--targets", "commands", targets="commands")


def _rejected(src, tmp_path, option: str, value: str, **config) -> None:
    """A bad setting is refused by the config and by the CLI, in one line and without a traceback."""
    with pytest.raises(DataError, match=f"{option} must be"):
        PreprocessConfig(**config)
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "preprocess", str(src), "--out", str(tmp_path / "x"),
                        option, value, "--text-encoders", "none"], capture_output=True, text=True)
    assert r.returncode == 1 and f"{option} must be" in r.stderr and "Traceback" not in r.stderr


def test_keypose_start_is_recorded_and_settings_do_not_mix(processed, tmp_path):
    """``--keypose-start`` changes the targets, so it is written to meta and each episode, and a
    folder made with the other rule is not resumed; one made before the option (3DDA's rule, the
    default) is."""
    from el3dd_core.geometry.trajectory import keyposes

    src, dst, meta = processed
    assert meta["keypose_start"] == "3dda"
    out = tmp_path / "gap"
    meta = preprocess(src, out, PreprocessConfig(keypose_start="gap"))
    assert meta["keypose_start"] == "gap"
    with h5py.File(out / meta["files"][0], "r") as h:
        assert h["targets"].attrs["keypose_start"] == "gap"
        robot = h["robot_obs"][:]
        np.testing.assert_array_equal(h["keyposes"][:], keyposes(robot[:, :3], robot[:, 14] > 0, start="gap"))
        np.testing.assert_array_equal(h["targets/start"][1:], h["keyposes"][:-1])
    with pytest.raises(DataError, match="--keypose-start gap"):
        preprocess(src, out, PreprocessConfig())
    before = tmp_path / "before"
    shutil.copytree(dst, before)
    for f in [before / "meta.json", *(before / ".segments").glob("*.json")]:  # as written before the option
        old = json.loads(f.read_text())
        old.pop("keypose_start")
        f.write_text(json.dumps(old))
    assert preprocess(src, before, PreprocessConfig())["keypose_start"] == "3dda"
    with pytest.raises(DataError, match="--keypose-start 3dda"):
        preprocess(src, before, PreprocessConfig(keypose_start="gap"))
    _rejected(src, tmp_path, "--keypose-start", "first", keypose_start="first")


def test_feature_cache(processed, tiny_rn_name):
    from el3dd_core.data.feature_cache import write_feature_cache
    from el3dd_core.encoders.image import ClipResNetTrunk

    _, dst, meta = processed
    trunk = ClipResNetTrunk(tiny_rn_name, None)
    assert write_feature_cache(dst, trunk) == meta["segments"]
    assert write_feature_cache(dst, trunk) == 0  # resumable: nothing redone
    ds = EpisodeDataset(dst, DatasetConfig(feature_cache=trunk.backbone_id))
    plain = EpisodeDataset(dst, DatasetConfig())
    s, p = ds[1], plain[1]
    assert "rgb" not in s and set(s["features"]) == {"res3", "res4", "res5"}
    assert s["features"]["res3"].shape == (2, trunk.channels["res3"], 20, 20)
    torch.testing.assert_close(s["pcd"], p["pcd"])
    fresh = trunk(p["rgb"])["res3"]  # the cache equals running the frozen trunk on the same images
    torch.testing.assert_close(s["features"]["res3"], fresh, atol=2e-2, rtol=2e-2)
    with pytest.raises(ValueError, match="un-augmented"):
        DatasetConfig(feature_cache=trunk.backbone_id, augment="rescale")
    with pytest.raises(DataError, match="no cached features"):
        EpisodeDataset(dst, DatasetConfig(feature_cache="clip-RN50-openai"))


def test_workers_give_the_same_files(processed, tmp_path):
    src, dst, meta = processed
    out = preprocess(src, tmp_path / "w2", PreprocessConfig(), workers=2)
    assert out["files"] == meta["files"]
    with h5py.File(dst / meta["files"][0], "r") as a, h5py.File(tmp_path / "w2" / meta["files"][0], "r") as b:
        np.testing.assert_array_equal(a["targets/trajectory"][:], b["targets/trajectory"][:])
        np.testing.assert_array_equal(a["rgb_gripper"][:], b["rgb_gripper"][:])


def test_a_shrinking_rescale_pads_by_reflection_not_with_points_at_the_origin(processed):
    """3DDA pads a shrunk image by reflection; zeros would add points at (0, 0, 0) that no camera saw."""
    _, dst, _ = processed
    ds = EpisodeDataset(dst, DatasetConfig(augment="rescale", rescale_range=(0.75, 0.75)))
    plain = EpisodeDataset(dst, DatasetConfig())
    a, b = ds[0], plain[0]
    assert a["pcd"].shape == b["pcd"].shape
    seen = b["pcd"].flatten(2)
    assert (a["pcd"].abs().sum(1) > 0).all() == (b["pcd"].abs().sum(1) > 0).all()
    lo, hi = seen.amin(-1)[..., None, None], seen.amax(-1)[..., None, None]
    assert ((a["pcd"] >= lo) & (a["pcd"] <= hi)).all()  # every point, padded ones too, within what the camera saw
    h = a["rgb"].shape[-1]
    edge = int(round(h * 0.75))
    torch.testing.assert_close(a["rgb"][..., edge, :edge], a["rgb"][..., edge - 2, :edge])  # the row past the edge mirrors
    with pytest.raises(ValueError, match="rescale_range must be"):
        DatasetConfig(augment="rescale", rescale_range=(0.4, 1.0))  # a pad longer than the shrunk image cannot reflect


def test_augmentation_varies_by_round_and_repeats_within_one(processed):
    _, dst, _ = processed
    ds = EpisodeDataset(dst, DatasetConfig(augment="rescale"))
    a = ds[0]["rgb"]
    torch.testing.assert_close(ds[0]["rgb"], a)  # same round, same draw: resumable
    ds.augment_round = 1
    others = [ds[0]["rgb"]]
    ds.augment_round = 2
    others.append(ds[0]["rgb"])
    assert any(not torch.equal(a, o) for o in others)  # a new round draws a new rescale


def test_augmented_samples_from_the_memory_cache_equal_those_read_from_disk(processed):
    """The memory cache keeps frames as observed and the rescale runs on a copy at every draw: a hit
    gives the sample a miss gives for the same (index, round), new rounds still draw new rescales,
    and the kept frame stays un-augmented."""
    _, dst, _ = processed
    cached = EpisodeDataset(dst, DatasetConfig(augment="rescale", memory_cache_gb=1))
    uncached = EpisodeDataset(dst, DatasetConfig(augment="rescale"))
    plain = EpisodeDataset(dst, DatasetConfig())
    draws = []
    for r in (0, 1, 2, 0):  # round 0 again: a hit
        cached.augment_round = uncached.augment_round = r
        hit_or_miss, read = cached[0], uncached[0]
        torch.testing.assert_close(hit_or_miss["rgb"], read["rgb"], rtol=0, atol=0)
        torch.testing.assert_close(hit_or_miss["pcd"], read["pcd"], rtol=0, atol=0)
        draws.append(hit_or_miss["rgb"])
    assert cached.memory_cached[0] == 1
    assert any(not torch.equal(draws[0], d) for d in draws[1:3])
    drawn = cached[0]
    drawn["rgb"].zero_(), drawn["pcd"].zero_()  # a caller's in-place change of an augmented hit stays its own
    fi, s, _ = cached.index[0]
    kept_rgb = cached.reader.kept(fi, s)[0]
    torch.testing.assert_close(kept_rgb, plain[0]["rgb"], rtol=0, atol=0)


def test_small_file_pool_closes_files_and_gives_the_same_samples(processed):
    """Datasets with more files than the descriptor limit allows read through a small pool of open
    files; evicted files are closed (the cheap way) and reopened, and samples do not change."""
    _, dst, _ = processed
    all_open = EpisodeDataset(dst, DatasetConfig())
    assert all_open.reader.max_open == len(all_open.files) >= 2
    pooled = EpisodeDataset(dst, DatasetConfig())
    pooled.reader.max_open = 1
    order = [i for i in range(len(pooled)) for _ in range(2)][::-1] + list(range(len(pooled)))
    for i in order:
        a, b = all_open[i], pooled[i]
        (open_fi,) = pooled.reader.open_files
        assert pooled.reader.open_count == 1 and pooled.reader.datasets(open_fi)
        for k in ("pcd", "rgb", "trajectory", "curr_gripper"):
            torch.testing.assert_close(a[k], b[k])
    assert all(pooled.reader.holds_small(fi) for fi in range(len(pooled.files)))  # they outlive their file's handle
    closed = [fi for fi in range(len(pooled.files)) if fi not in pooled.reader.open_files]
    assert closed  # evicted files were really closed: HDF5 refuses to reopen an open file for writing
    all_open.reader.close_all()
    with h5py.File(dst / pooled.files[closed[0]], "r+") as h:
        assert "rgb_static" in h


@pytest.mark.parametrize("model_size", [None, 96, 37])
def test_samples_equal_lifting_every_pixel_then_resizing(processed, model_size):
    """A training sample's points and images are, bit for bit, those of the processing inference applies
    to a live frame, written out here from the h5 arrays: every pixel lifted, the nearest resize to
    ``resize``, the crop, then the policy's resize (nearest for points, bilinear for RGB). A faster data
    path (e.g. lifting only the pixels a sample keeps) must keep to it: float64 pixel indices, for one,
    pick other gripper pixels than the float32 points do."""
    import torch.nn.functional as F

    from el3dd_core.encoders.image import prepare_rgb

    _, dst, _ = processed
    ds = EpisodeDataset(dst, DatasetConfig(observations="frames", model_image_size=model_size))
    cfg, checked = ds.cfg, 0
    for i in range(0, len(ds), max(1, len(ds) // 6)):
        got = ds[i]
        fi, t, _ = ds.index[i]
        with h5py.File(dst / ds.files[fi], "r") as h:
            for c, cam in enumerate(cfg.cameras):
                depth = torch.from_numpy(h[f"depth_{cam}"][t].astype(np.float32))[None]
                K = torch.from_numpy(h[f"intrinsics_{cam}"][t : t + 1]).float()
                T = torch.from_numpy(h[f"T_world_cam_{cam}"][t : t + 1]).float()
                pts = lift_depth(depth, K, T)
                if pts.shape[-1] != cfg.resize:
                    pts = F.interpolate(pts, size=(cfg.resize, cfg.resize), mode="nearest")
                lo, hi = cfg.crop
                pts = pts[..., lo:hi, lo:hi]
                rgb = prepare_rgb(h[f"rgb_{cam}"][t], cfg.resize, cfg.crop)[None]
                if model_size is not None and model_size != hi - lo:
                    pts = F.interpolate(pts, size=(model_size, model_size), mode="nearest")
                    rgb = F.interpolate(rgb, size=(model_size, model_size), mode="bilinear", align_corners=False)
                assert torch.equal(got["pcd"][c], pts[0]), (i, cam)
                assert torch.equal(got["rgb"][c], rgb[0]), (i, cam)
                checked += 1
    assert checked >= 4


def test_memory_cache_gives_the_same_samples_within_its_budget(processed, tiny_rn_name):
    """Kept samples equal freshly read ones, the budget bounds what is kept, and a kept sample is not
    read from disk again (its file's image datasets are gone, yet it still comes back)."""
    from el3dd_core.data.feature_cache import write_feature_cache
    from el3dd_core.encoders.image import ClipResNetTrunk

    _, dst, _ = processed
    plain = EpisodeDataset(dst, DatasetConfig())
    one = plain[0]
    per_sample = sum(one[k].numel() * one[k].element_size() for k in ("rgb", "pcd"))
    kept = EpisodeDataset(dst, DatasetConfig(memory_cache_gb=2.5 * per_sample / 2**30))
    for _ in range(2):
        for i in range(len(kept)):
            a, b = plain[i], kept[i]
            for k in ("pcd", "rgb", "trajectory", "curr_gripper"):
                assert torch.equal(a[k], b[k]), k
    assert kept.memory_cached == (2, 2 * per_sample)
    fi = kept.index[0][0]
    kept.reader.datasets(fi).clear()  # reading the images of sample 0 again would fail
    changed = kept[0]
    changed["rgb"].zero_(), changed["pcd"].zero_()  # a caller's in-place change stays its own
    assert torch.equal(kept[0]["rgb"], one["rgb"]) and torch.equal(kept[0]["pcd"], one["pcd"])
    trunk = ClipResNetTrunk(tiny_rn_name, None)
    write_feature_cache(dst, trunk)
    feats = EpisodeDataset(dst, DatasetConfig(feature_cache=trunk.backbone_id, memory_cache_gb=1))
    first = feats[1]["features"]["res3"].clone()
    assert torch.equal(feats[1]["features"]["res3"], first) and feats.memory_cached[0] == 1
    with pytest.raises(ValueError, match="memory_cache_gb"):
        DatasetConfig(memory_cache_gb=-1)


def test_paraphrases_are_every_training_sentence_of_each_task_and_are_embedded(processed):
    """A desk split trains on all of the desk's training sentences of its tasks (and never the held-out one)."""
    from el3dd_core.data.embeddings import read_embeddings
    from el3dd_core.tasks.instructions import EVAL_INSTRUCTIONS, TRAIN_INSTRUCTIONS

    _, dst, meta = processed
    table = json.loads((dst / "paraphrases.json").read_text())
    assert table["source"] == "annotations + the desk training sentences"
    recorded = json.loads((dst / "instructions.json").read_text())
    assert set(table["tasks"]) == {v["task"] for v in recorded.values()}
    for task, sentences in table["tasks"].items():
        assert set(sentences) == set(TRAIN_INSTRUCTIONS[task]) and EVAL_INSTRUCTIONS[task] not in sentences
    for name in meta["embeddings"]:
        _, feats, _ = read_embeddings(dst / "embeddings" / f"{name}.h5")
        assert all(s in feats for ss in table["tasks"].values() for s in ss)


def test_paraphrases_of_a_calvin_split_are_its_own_annotations(tmp_path):
    from el3dd_core.data.preprocess import write_paraphrases

    summaries = [{"task": "open_drawer", "instruction": "pull the handle"}, {"task": "open_drawer", "instruction": "open it"},
                 {"task": "open_drawer", "instruction": "open it"}, {"task": "turn_on_led", "instruction": "press the button"}]
    assert write_paraphrases(tmp_path, tmp_path, summaries) == {"open_drawer": ["open it", "pull the handle"],
                                                                "turn_on_led": ["press the button"]}
    assert json.loads((tmp_path / "paraphrases.json").read_text())["source"] == "annotations"


def test_paraphrases_of_a_desk_split_come_from_the_set_it_was_annotated_with(tmp_path):
    """``collect --instructions calvin`` data trains on CALVIN's training sentences, never the desk's."""
    from el3dd_core.data.preprocess import write_paraphrases
    from el3dd_core.tasks.instructions import TRAIN_INSTRUCTIONS, evaluation_sentences, training_sentences

    calvin = training_sentences("calvin")
    summaries = [{"task": "open_drawer", "instruction": calvin["open_drawer"][0]}]
    (tmp_path / "collect.json").write_text(json.dumps({"instructions": "calvin"}))
    table = write_paraphrases(tmp_path, tmp_path, summaries)
    assert set(table["open_drawer"]) == set(calvin["open_drawer"])
    assert evaluation_sentences("calvin")["open_drawer"] not in table["open_drawer"]
    (tmp_path / "collect.json").write_text(json.dumps({}))  # a manifest from before the option: the desk's
    assert set(write_paraphrases(tmp_path, tmp_path, summaries)["open_drawer"]) == (
        set(TRAIN_INSTRUCTIONS["open_drawer"]) | {calvin["open_drawer"][0]})


def test_paraphrase_draws_stay_in_the_task_vary_by_round_and_share_one_sentence(processed):
    """Each draw carries one training sentence of its task, the same one in every embedding, drawn from
    (seed, index, round): fresh every step, the same again for a resumed run; nothing else changes."""
    from el3dd_core.data.embeddings import read_embeddings

    _, dst, meta = processed
    names = tuple(meta["embeddings"])
    table = json.loads((dst / "paraphrases.json").read_text())["tasks"]
    feats = {n: read_embeddings(dst / "embeddings" / f"{n}.h5")[1] for n in names}
    ds = EpisodeDataset(dst, DatasetConfig(embeddings=names, instructions="paraphrases"))
    recorded = EpisodeDataset(dst, DatasetConfig(embeddings=names))
    with h5py.File(dst / meta["files"][0], "r") as h:
        assert recorded[0]["instruction"] == h.attrs["instruction"]
    seen = []
    for r in range(12):
        ds.augment_round = r
        s = ds[0]
        assert s["instruction"] in table[s["task"]]
        for n in names:
            torch.testing.assert_close(s[f"text_{n}"], torch.from_numpy(feats[n][s["instruction"]]))
        seen.append(s["instruction"])
    assert len(set(seen)) >= 4
    ds.augment_round = 5
    assert ds[0]["instruction"] == seen[5]
    torch.testing.assert_close(ds[0]["trajectory"], recorded[0]["trajectory"])
    torch.testing.assert_close(ds[0]["rgb"], recorded[0]["rgb"])
    with pytest.raises(ValueError, match="instructions must be one of"):
        DatasetConfig(instructions="any")


def test_paraphrases_need_the_table_and_its_embeddings(processed, tmp_path):
    _, dst, meta = processed
    names = tuple(meta["embeddings"])
    copy = tmp_path / "old"
    shutil.copytree(dst, copy)
    (copy / "paraphrases.json").unlink()
    with pytest.raises(DataError, match=r"paraphrases.json: missing .* run el3dd preprocess again"):
        EpisodeDataset(copy, DatasetConfig(embeddings=names, instructions="paraphrases"))
    EpisodeDataset(copy, DatasetConfig(embeddings=names))  # recorded instructions need no table
    table = json.loads((dst / "paraphrases.json").read_text())
    next(iter(table["tasks"].values())).append("a sentence nobody embedded")
    (copy / "paraphrases.json").write_text(json.dumps(table))
    with pytest.raises(DataError, match=r"\.h5: has no embedding for the paraphrase 'a sentence nobody embedded'"):
        EpisodeDataset(copy, DatasetConfig(embeddings=names, instructions="paraphrases"))
