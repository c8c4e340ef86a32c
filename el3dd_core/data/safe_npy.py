"""Reading CALVIN's pickled ``.npy`` files without running code from them.

CALVIN stores ``lang_annotations/auto_lang_ann.npy`` and ``scene_info.npy`` as ``np.save`` of a
dict: a 0-d object array whose payload is a pickle. ``np.load(..., allow_pickle=True)`` would
import and call whatever that pickle names, so a crafted dataset could run code on the machine
that preprocesses or visualizes it. Here the ``.npy`` header is parsed with numpy's own
``numpy.lib.format`` functions and the payload is unpickled by ``SafeUnpickler``, which admits
only what these files hold:

* numpy arrays (``_reconstruct`` + ``ndarray``), numpy scalars (``scalar``) and plain dtypes
  (``dtype``: bool, integer, float, complex, bytes, str and object; no structured, sub-array,
  datetime or user dtypes), under both the ``numpy.core`` (numpy 1) and ``numpy._core`` (numpy 2)
  module names;
* dicts, lists, tuples, sets, strings, bytes and numbers (pickle builds these without globals;
  the matching ``builtins`` types are admitted too), and ``collections.OrderedDict``.

The admitted numpy callables are wrappers, never numpy's own classes, and every ``BUILD``
(``__setstate__``) is checked before it is applied: numpy's own unpickling trusts its input and
can be made to read raw bytes as object pointers (``numpy.ndarray`` called on a buffer, a dtype
state with forged flags or size, an object array whose item list is shorter than its shape).
Only what numpy itself writes for arrays, scalars and dtypes gets through. Anything else raises
``UnsafeNpyError`` naming the file and what was refused, before it is imported or called.

Plain (non-object) ``.npy`` arrays are read with ``allow_pickle=False``.
"""

from __future__ import annotations

import collections
import math
import pickle
import re
from pathlib import Path
from typing import ClassVar

import numpy as np
from numpy.lib import format as npy_format

HOLDS = "CALVIN's .npy files hold only arrays, dicts, lists, strings and numbers"


class UnsafeNpyError(ValueError):
    """A pickled ``.npy`` that is unreadable or asks for more than arrays, dicts, lists, strings and
    numbers; the message is one line naming the file and the problem."""


class _Refused(pickle.UnpicklingError):
    """Raised inside the unpickler; ``load_npy`` adds the file name."""


try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray


class _NdarrayToken:
    """Stands in for ``numpy.ndarray`` inside a pickle: only ``_reconstruct`` accepts it."""

    def __new__(cls, *args, **kwargs):
        raise _Refused("refused to call numpy.ndarray directly")


# What numpy writes: 'f4', '<U12', 'O8', 'b1', 'i8', 'S3', ...
_DTYPE_SPEC = re.compile(r"[<>|=]?[?bBhHiIlLqQpPefdgFDGbiufcSUO]\d{0,10}")
_DTYPE_KINDS = set("biufcSUO")


def _reconstruct(cls, shape, typecode):
    if cls is not _NdarrayToken or shape != (0,) or typecode != b"b":
        raise _Refused("refused a numpy _reconstruct call that numpy's array pickles never make")
    return _multiarray._reconstruct(np.ndarray, (0,), b"b")


def _dtype(spec, align=False, copy=True):
    if not isinstance(spec, str) or not _DTYPE_SPEC.fullmatch(spec) or not isinstance(align, bool):
        raise _Refused(f"refused to unpickle numpy dtype {spec!r}")
    d = np.dtype(spec, align, True)  # always a copy: the pickle's state is applied to it, not to numpy's own
    if d.kind not in _DTYPE_KINDS or d.fields is not None or d.subdtype is not None or d.metadata is not None:
        raise _Refused(f"refused to unpickle numpy dtype {spec!r}")
    return d


def _scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype) or dtype.hasobject or type(data) is not bytes or len(data) != dtype.itemsize:
        raise _Refused("refused a numpy scalar call that numpy's scalar pickles never make")
    return _multiarray.scalar(dtype, data)


_NUMPY = {"_reconstruct": _reconstruct, "scalar": _scalar}
ADMITTED = {
    **{(mod, name): fn for mod in ("numpy.core.multiarray", "numpy._core.multiarray") for name, fn in _NUMPY.items()},
    ("numpy", "ndarray"): _NdarrayToken,
    ("numpy", "dtype"): _dtype,
    ("collections", "OrderedDict"): collections.OrderedDict,
    **{("builtins", t.__name__): t for t in (dict, list, tuple, set, frozenset, str, bytes, bytearray,
                                             int, float, complex, bool)},
}


def _dtype_state(d: np.dtype, state):
    """The state to apply to a dtype ``_dtype`` made: numpy's own state for it, with only the
    pickle's byte order taken over (for a numeric dtype). The pickle's shape of the state must be
    what numpy writes for a plain dtype, ``(3, byteorder, None, None, None, elsize, alignment,
    flags)``, with the dtype's own size; its flags and alignment are never applied (forged flags
    could turn raw bytes into object pointers; a forged size could make an array read past its
    buffer), so files written by numpy 1 and 2 read alike."""
    own = d.__reduce__()[2]
    ok = isinstance(state, tuple) and len(state) in (8, 9) and state[0] in (3, 4)
    if ok:
        _, order, subarray, names, fields, elsize = state[:6]
        meta = state[8] if len(state) == 9 else None
        ok = (isinstance(order, str) and order in (d.byteorder, *(("<", ">", "=") if d.byteorder in "<>=" else ()))
              and subarray is None and names is None and fields is None and meta is None
              and type(elsize) is int and elsize == own[5])
    if not ok:
        raise _Refused(f"refused a numpy dtype state {state!r:.80} that numpy never writes for {d}")
    return (own[0], order, *own[2:])


def _check_array_state(state) -> None:
    """An array's pickled state, as numpy writes it: ``(1, shape, dtype, fortran, data)`` with
    ``data`` the raw bytes, or for an object array the list of its items, of exactly the shape's
    size (numpy itself does not check a list's length and reads past a short one)."""
    ok = isinstance(state, tuple) and len(state) == 5 and state[0] == 1
    if ok:
        _, shape, dtype, fortran, data = state
        ok = (isinstance(shape, tuple) and len(shape) <= 32 and all(type(n) is int and n >= 0 for n in shape)
              and isinstance(dtype, np.dtype) and type(fortran) is bool)
        if ok:
            count = math.prod(shape)
            ok = (type(data) is list and len(data) == count if dtype.hasobject
                  else type(data) is bytes and len(data) == count * dtype.itemsize)
    if not ok:
        raise _Refused("refused a numpy array state that numpy never writes")


class SafeUnpickler(pickle._Unpickler):
    """A ``pickle`` unpickler that imports nothing: ``find_class`` answers from ``ADMITTED`` and
    ``BUILD`` (``__setstate__``) is applied only to numpy arrays and checked dtypes.

    It is pickle's own Python implementation (the C one cannot vet ``BUILD``) with one opcode
    replaced; every other opcode is pickle's."""

    def find_class(self, module, name):
        try:
            return ADMITTED[(module, name)]
        except (KeyError, TypeError):
            raise _Refused(f"refused to unpickle {module}.{name}") from None

    def _load_build(self):
        stack = self.stack
        state = stack.pop()
        inst = stack[-1]
        if isinstance(inst, np.dtype):
            state = _dtype_state(inst, state)
        elif type(inst) is np.ndarray:
            _check_array_state(state)
        else:
            raise _Refused(f"refused to set the state of a {type(inst).__name__}")
        inst.__setstate__(state)

    dispatch: ClassVar[dict] = dict(pickle._Unpickler.dispatch)
    dispatch[pickle.BUILD[0]] = _load_build


def _read_header(fp, path: Path):
    try:
        version = npy_format.read_magic(fp)
        if version == (1, 0):
            return npy_format.read_array_header_1_0(fp)
        if version == (2, 0):
            return npy_format.read_array_header_2_0(fp)
    except ValueError as e:
        raise UnsafeNpyError(f"{path}: not a .npy file ({e})") from None
    raise UnsafeNpyError(f"{path}: .npy format version {version[0]}.{version[1]} is not one np.save writes for objects")


def load_npy(path: str | Path) -> np.ndarray:
    """The array in ``path``; an object array's pickle is read by ``SafeUnpickler``.

    Raises ``UnsafeNpyError`` (one line, naming the file) for a refused pickle or a malformed
    file; ``OSError`` when the file cannot be opened."""
    path = Path(path)
    with open(path, "rb") as fp:
        shape, _fortran, dtype = _read_header(fp, path)
        if not dtype.hasobject:
            fp.seek(0)
            try:
                return npy_format.read_array(fp, allow_pickle=False)
            except ValueError as e:
                raise UnsafeNpyError(f"{path}: cannot be read ({e})") from None
        try:
            arr = SafeUnpickler(fp).load()
        except _Refused as e:
            raise UnsafeNpyError(f"{path}: {e} ({HOLDS})") from None
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError,
                KeyError, OverflowError, MemoryError, RecursionError) as e:
            why = f"{type(e).__name__}: {str(e)[:120]}" if str(e) else type(e).__name__
            raise UnsafeNpyError(f"{path}: corrupt or truncated object payload ({why})") from None
    if type(arr) is not np.ndarray or arr.dtype != dtype or arr.shape != shape:
        raise UnsafeNpyError(f"{path}: the pickled payload is not the {dtype} array of shape {shape} its header declares")
    return arr


def load_pickled_object(path: str | Path):
    """What ``np.save(path, obj, allow_pickle=True)`` stored for a non-array ``obj`` (a dict, for
    CALVIN): ``np.load(path, allow_pickle=True).item()``, without running code from the file."""
    arr = load_npy(path)
    if arr.shape != ():
        raise UnsafeNpyError(f"{path}: holds an array of shape {arr.shape}, not one pickled object")
    return arr.item()
