"""CALVIN's pickled .npy files are read without running code from them."""

import builtins
import collections
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from numpy.lib import format as npy_format
from typer.testing import CliRunner

from el3dd_core.data.calvin_split import DataError, read_segments, scene_of
from el3dd_core.data.safe_npy import UnsafeNpyError, load_npy, load_pickled_object


def calvin_annotations():
    return {"language": {"ann": ["pick up the red block", "open the drawer"], "task": ["lift_red_block_table", "open_drawer"],
                         "emb": np.zeros((2, 1, 384), np.float32)},
            "info": {"indx": [(0, 10), (11, 20)], "episodes": []}}


class RunsShell:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class ExecsPython:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return builtins.exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


class OpensFile:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return builtins.open, (str(self.marker), "w")


class ForgedObjectDtype:
    """An object dtype whose state clears its flags: numpy would then read raw bytes as pointers."""

    def __reduce__(self):
        return np.dtype, ("O8", False, True), (3, "|", None, None, None, -1, -1, 0)


class ForgedObjectArray:
    """Raw bytes as an object array, through that dtype."""

    def __reduce__(self):
        reconstruct = np.array([None], dtype=object).__reduce__()[0]  # numpy's own _reconstruct
        return reconstruct, (np.ndarray, (0,), b"b"), (1, (2,), ForgedObjectDtype(), False, b"\0" * 16)


class GrownStrDtype:
    """A str dtype whose state claims 100 times its size: an array would read past its buffer."""

    def __reduce__(self):
        return np.dtype, ("U1", False, True), (3, "<", None, None, None, 400, 4, 8)


class ShortObjectArray:
    """An object array of 10 items pickled with 1: numpy would read past the list."""

    def __reduce__(self):
        reconstruct = np.array([None], dtype=object).__reduce__()[0]  # numpy's own _reconstruct
        return reconstruct, (np.ndarray, (0,), b"b"), (1, (10,), np.dtype("O"), False, [1])


class RawObjectArray:
    def __reduce__(self):
        return np.ndarray, ((2,), np.dtype("O"), b"\0" * 16)


def _save(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    np.save(path, obj, allow_pickle=True)
    return path


@pytest.mark.parametrize("payload,refused", [(RunsShell, "system"), (ExecsPython, "builtins.exec"),
                                             (OpensFile, "open")])
def test_a_pickle_that_would_run_code_is_refused_and_runs_nothing(tmp_path, payload, refused):
    marker = tmp_path / "MARKER"
    path = _save(tmp_path / "auto_lang_ann.npy", {"language": {"ann": [payload(marker)]}})
    with pytest.raises(UnsafeNpyError) as e:
        load_pickled_object(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{path}: refused to unpickle ") and refused in msg
    assert "arrays, dicts, lists, strings and numbers" in msg
    assert not marker.exists()
    np.load(path, allow_pickle=True)  # the unguarded reader runs it: the payload is live
    assert marker.exists()


@pytest.mark.parametrize("payload,problem", [(ForgedObjectArray, "array state"), (GrownStrDtype, "dtype state"),
                                             (ShortObjectArray, "array state"), (RawObjectArray, "numpy.ndarray directly")])
def test_numpy_pickles_numpy_never_writes_are_refused(tmp_path, payload, problem):
    path = _save(tmp_path / "scene_info.npy", {"a": payload()})
    with pytest.raises(UnsafeNpyError, match=problem):
        load_pickled_object(path)


def test_a_dtype_keeps_numpys_own_flags_whatever_the_pickle_says(tmp_path):
    d = load_pickled_object(_save(tmp_path / "x.npy", {"a": ForgedObjectDtype()}))["a"]
    assert d == np.dtype("O") and d.hasobject and d.flags == np.dtype("O").flags


@pytest.mark.parametrize("obj", [np.ma.masked_array([1, 2]), np.rec.array([(1,)], dtype=[("a", "i4")]), np.dtype([("a", "O")]),
                                 np.array(["2020-01-01"], "datetime64[D]"), collections.Counter(a=1)])
def test_anything_beyond_plain_arrays_dicts_lists_strings_and_numbers_is_refused(tmp_path, obj):
    with pytest.raises(UnsafeNpyError, match="refused"):
        load_pickled_object(_save(tmp_path / "x.npy", {"a": obj}))


def test_a_calvin_annotation_round_trips_exactly(tmp_path):
    ann = calvin_annotations()
    got = load_pickled_object(_save(tmp_path / "auto_lang_ann.npy", ann))
    assert got.keys() == ann.keys() and got["info"] == ann["info"] and type(got["info"]["indx"][0]) is tuple
    assert got["language"]["ann"] == ann["language"]["ann"] and got["language"]["task"] == ann["language"]["task"]
    emb = got["language"]["emb"]
    assert emb.dtype == np.float32 and emb.shape == (2, 1, 384) and np.array_equal(emb, ann["language"]["emb"])


def test_numpy_values_of_every_plain_kind_round_trip(tmp_path):
    obj = {"scalars": [np.int64(3), np.float32(2.5), np.str_("hé"), np.bool_(True), np.uint8(7), np.complex64(1j)],
           "arrays": [np.arange(6).reshape(2, 3).T, np.array(["ab", "c"]), np.array([b"x"]), np.array([1.0], ">f8"),
                      np.array([{"nested": [1, "a"]}, None], dtype=object), np.zeros((0, 3))],
           "python": [collections.OrderedDict(a=1), {1, 2}, frozenset([3]), b"raw", 2**70, None, True, 1.5, ("t",)]}
    path = _save(tmp_path / "x.npy", obj)
    assert repr(load_pickled_object(path)) == repr(np.load(path, allow_pickle=True).item())


def test_files_written_with_numpy_1_module_names_load(tmp_path):
    """Files saved under numpy 1.x name numpy.core.multiarray; protocol 3 spells globals as text."""
    ann = calvin_annotations()
    body = pickle.dumps(np.array(ann, dtype=object), protocol=3).replace(b"numpy._core.multiarray\n", b"numpy.core.multiarray\n")
    assert b"numpy.core.multiarray\n" in body
    path = tmp_path / "auto_lang_ann.npy"
    with open(path, "wb") as f:
        npy_format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        f.write(body)
    got = load_pickled_object(path)
    assert got["info"] == ann["info"] and np.array_equal(got["language"]["emb"], ann["language"]["emb"])


def test_plain_arrays_load_without_pickle_and_bad_files_are_named(tmp_path):
    ids = np.array([[0, 64], [65, 120]], np.int64)
    np.save(tmp_path / "ep_start_end_ids.npy", ids)
    got = load_npy(tmp_path / "ep_start_end_ids.npy")
    assert got.dtype == ids.dtype and np.array_equal(got, ids)
    with pytest.raises(UnsafeNpyError, match="not one pickled object"):
        load_pickled_object(tmp_path / "ep_start_end_ids.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(UnsafeNpyError, match="junk.npy: not a .npy file"):
        load_npy(tmp_path / "junk.npy")
    whole = _save(tmp_path / "t.npy", calvin_annotations()).read_bytes()
    (tmp_path / "t.npy").write_bytes(whole[:300])
    with pytest.raises(UnsafeNpyError, match="t.npy: corrupt or truncated"):
        load_pickled_object(tmp_path / "t.npy")


def test_what_collect_writes_loads_through_the_safe_reader(desk_data):
    out, _, summary = desk_data
    for name in ("lang_annotations/auto_lang_ann.npy", "scene_info.npy"):
        assert repr(load_pickled_object(out / name)) == repr(np.load(out / name, allow_pickle=True).item())
    for name in ("ep_start_end_ids.npy", "ep_lens.npy"):
        assert np.array_equal(load_npy(out / name), np.load(out / name))
    segs = read_segments(out)
    assert len(segs) == summary["successful_subtasks"] and scene_of(out, segs[0].start) == "desk"


def _malicious_split(tmp_path):
    marker = tmp_path / "MARKER"
    split = tmp_path / "split"
    path = _save(split / "lang_annotations" / "auto_lang_ann.npy",
                 {"language": {"ann": ["x"], "task": [RunsShell(marker)]}, "info": {"indx": [(0, 1)]}})
    return split, path, marker


def test_reading_a_malicious_split_is_a_data_error(tmp_path):
    split, path, marker = _malicious_split(tmp_path)
    with pytest.raises(DataError, match="refused to unpickle") as e:
        read_segments(split)
    assert str(path) in str(e.value) and not marker.exists()


def test_cli_refuses_a_malicious_annotation_in_one_line(tmp_path):
    split, _, marker = _malicious_split(tmp_path)
    r = subprocess.run([sys.executable, "-m", "el3dd_cli.main", "preprocess", str(split), "--out", str(tmp_path / "o"),
                        "--text-encoders", "none"], capture_output=True, text=True, check=False)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and len(lines) == 1 and "Traceback" not in r.stderr + r.stdout
    assert "auto_lang_ann.npy" in lines[0] and "refused to unpickle" in lines[0] and "system" in lines[0]
    assert not marker.exists() and not (tmp_path / "o").exists()

    from el3dd_cli.main import app

    res = CliRunner().invoke(app, ["visualize", str(split), "--save", str(tmp_path / "o.rrd")])
    assert res.exit_code == 1 and "auto_lang_ann.npy" in res.output and "refused to unpickle" in res.output
    assert not marker.exists()
