"""Reading pickles someone else wrote: info and prediction pickles without running their code.

`pickle.load` calls whatever global a file names (`os.system`, `builtins.eval`, ...), so an
info pkl downloaded with a dataset, or a predictions pkl a colleague sent, could run anything.
`safe_load` / `load_pickle` read them with an unpickler that admits only what those files hold
(docs/DATASETS.md, "Untrusted input"):

- dicts, lists, tuples, str, bytes, int, float, bool, None (pickle opcodes, no global needed);
- the globals `builtins.{set, frozenset, complex, bytes, bytearray}`, `collections.OrderedDict`
  (and their Python 2 names `__builtin__.*`), `_codecs.encode` for latin-1 only (protocol <= 2
  writes bytes that way);
- numpy arrays, scalars and dtypes, pickled by numpy 1.x (`numpy.core.*`) or 2.x
  (`numpy._core.*`): `numpy.ndarray`, `numpy.dtype`, `numpy[._]core.multiarray._reconstruct`,
  `numpy[._]core.multiarray.scalar`, `numpy[._]core.numeric._frombuffer` (protocol 5). Object
  arrays are admitted when their elements are; structured dtypes with object fields are not.

Anything else is refused before it is called: one ValueError naming the file and the global.
That includes the dtype classes of `numpy.dtypes` (`Float32DType`, ...): pickles hold them only
when they store a dtype class itself, and calling one returns numpy's shared dtype instance.

numpy's reconstructors trust their input (a crafted dtype state, or `ndarray(...)` on a bytes
buffer, forges object pointers), so: `numpy.ndarray` is only the type argument of
`_reconstruct`; a pickled dtype or array is first a stand-in (`_DtypeStub`, `_ArrayStub`) whose
`__setstate__` builds the real object from a checked state (a dtype state must give the dtype
numpy builds from the same fields, on a fresh copy); the stand-ins are swapped for the real
objects before `safe_load` returns. The C unpickler does the rest: reading takes 2 to 4 times
as long as `pickle.load` (the Python stand-ins), not the ~10 times of the pure-Python unpickler.
"""

from __future__ import annotations

import _compat_pickle
import collections
import importlib
import importlib.util
import io
import os
import pickle
import re
import struct
from pathlib import Path
from typing import Any, BinaryIO, Callable, Dict, Optional, Tuple, Union

import numpy as np

__all__ = [
    "ADMITTED",
    "RefusedInputError",
    "dump_pickle_atomic",
    "load_checkpoint_file",
    "load_pickle",
    "loads",
    "safe_load",
]

PathLike = Union[str, "os.PathLike[str]"]
WHAT_IS_ADMITTED = "info pickles may hold only numpy arrays, dicts, lists, tuples and scalars"

# Errors a truncated or corrupt pickle raises from the pure-Python unpickler.
_CORRUPT = (
    pickle.UnpicklingError,
    EOFError,
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    AttributeError,
    struct.error,
    OverflowError,
    MemoryError,
    RecursionError,
)

_NUMPY_CORE = "numpy._core" if importlib.util.find_spec("numpy._core") is not None else "numpy.core"


class RefusedInputError(ValueError):
    """A pickle or checkpoint holds something outside what is admitted (not mere corruption)."""


class _Refused(pickle.UnpicklingError):
    """An admitted-types violation (not corruption): reported as 'refused to unpickle'."""


class _NDArrayType:
    """Stands for `numpy.ndarray` in a pickle: the type argument of `_reconstruct` only.

    Calling `numpy.ndarray(shape, dtype=object, buffer=...)` reads pointers from the buffer."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise _Refused("'numpy.ndarray' called directly (only numpy's _reconstruct may use it)")


_NDARRAY = _NDArrayType()


def _latin1_encode(obj: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    """`_codecs.encode` as protocol <= 2 uses it for bytes: str -> latin-1, nothing else."""
    if not isinstance(obj, str) or str(encoding).lower().replace("_", "-") not in (
        "latin1",
        "latin-1",
        "iso-8859-1",
    ):
        raise _Refused(f"'_codecs.encode' with {type(obj).__name__} / {encoding!r} (only latin-1)")
    return obj.encode("latin-1", errors)


# (module, name) -> what find_class returns, for the globals that need no unpickler state.
ADMITTED: Dict[Tuple[str, str], Any] = {
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "complex"): complex,
    ("builtins", "bytes"): bytes,
    ("builtins", "bytearray"): bytearray,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): _latin1_encode,
    ("numpy", "ndarray"): _NDARRAY,
}

# numpy's reconstructors, by (module, name): find_class gives the checked stand-ins.
_NUMPY_FUNCS = {
    ("numpy", "dtype"): "dtype",
    ("numpy.core.multiarray", "_reconstruct"): "_reconstruct",
    ("numpy._core.multiarray", "_reconstruct"): "_reconstruct",
    ("numpy.core.multiarray", "scalar"): "scalar",
    ("numpy._core.multiarray", "scalar"): "scalar",
    ("numpy.core.numeric", "_frombuffer"): "_frombuffer",
    ("numpy._core.numeric", "_frombuffer"): "_frombuffer",
}


def _numpy_core(module: str, name: str) -> Callable[..., Any]:
    return getattr(importlib.import_module(f"{_NUMPY_CORE}.{module}"), name)


_RECONSTRUCT = _numpy_core("multiarray", "_reconstruct")
_SCALAR = _numpy_core("multiarray", "scalar")
_FROMBUFFER = _numpy_core("numeric", "_frombuffer")


def _rebuilt_dtype(d: np.dtype) -> np.dtype:
    """The dtype numpy's constructors build from `d`'s description (they validate offsets,
    sizes and object fields, and derive the flags); a dtype state that disagrees is forged."""
    if d.subdtype is not None:
        base, shape = d.subdtype
        return np.dtype((_rebuilt_dtype(base), shape))
    if d.names is not None:
        spec: Dict[str, Any] = {
            "names": list(d.names),
            "formats": [_rebuilt_dtype(d.fields[n][0]) for n in d.names],
            "offsets": [d.fields[n][1] for n in d.names],
            "itemsize": d.itemsize,
        }
        titles = [d.fields[n][2] if len(d.fields[n]) > 2 else None for n in d.names]
        if any(t is not None for t in titles):
            spec["titles"] = titles
        return np.dtype(spec, align=d.isalignedstruct)
    return np.dtype(d.str)


def _check_dtype(d: np.dtype) -> None:
    if d.hasobject and (d.names is not None or d.subdtype is not None):
        raise _Refused(f"a numpy dtype with object fields ({d!r}; only plain object arrays)")
    try:
        ref = _rebuilt_dtype(d)
        same = (
            ref == d
            and ref.itemsize == d.itemsize
            and ref.flags == d.flags
            and ref.alignment == d.alignment
            and ref.hasobject == d.hasobject
        )
    except (TypeError, ValueError, KeyError, IndexError, OverflowError) as err:
        raise _Refused(f"an inconsistent numpy dtype ({err})") from None
    if not same:
        raise _Refused(f"an inconsistent numpy dtype state (claims {d!r}, flags {d.flags})")


class _DtypeStub:
    """A pickled `numpy.dtype(str, align, copy)`: `real` is a fresh copy, replaced by a checked
    copy when the state comes (BUILD), so no dtype anyone holds is ever changed."""

    __slots__ = ("args", "real", "built")

    def __init__(self, obj: Any, align: Any = False, copy: Any = True) -> None:
        if not isinstance(obj, str) or align not in (0, 1) or copy not in (0, 1):
            raise _Refused(f"'numpy.dtype' of {type(obj).__name__} (numpy pickles a str)")
        # Always a copy: a state applied to numpy's shared float64 dtype would change it.
        self.args = (obj, bool(align), True)
        self.real = np.dtype(*self.args)
        self.built = False
        if self.real.hasobject and self.real != np.dtype(object):
            raise _Refused(f"a numpy dtype with object fields ({obj!r}; only plain object arrays)")

    def __setstate__(self, state: Any) -> None:
        if self.built:
            raise _Refused("a second state for one numpy dtype")
        self.built = True
        flat = isinstance(state, tuple) and all(type(s) in _FLAT for s in state)
        key = (self.args, state) if flat else None
        if key is not None and key in _CHECKED:  # the same simple dtype, seen before
            self.real = _CHECKED[key]
            return
        scratch = np.dtype(*self.args)
        try:
            scratch.__setstate__(state if flat else _real_dtypes(state))
        except (TypeError, ValueError, OverflowError) as err:
            raise _Refused(f"an invalid numpy dtype state ({err})") from None
        _check_dtype(scratch)
        self.real = scratch
        if key is not None:
            if len(_CHECKED) > 4096:
                _CHECKED.clear()
            _CHECKED[key] = scratch


_FLAT = frozenset([int, str, type(None), bool])
# Checked dtypes of flat states (no fields), shared: nothing hands out a dtype's __setstate__.
_CHECKED: Dict[Tuple[tuple, tuple], np.dtype] = {}


class _ArrayStub:
    """A pickled `_reconstruct(ndarray, shape, dtype)`: `real` gets its state (BUILD) with the
    stand-ins in it replaced by real dtypes and objects."""

    __slots__ = ("real", "built", "resolve")

    def __init__(self, real: np.ndarray, resolve: Callable[[Any], Any]) -> None:
        self.real, self.built, self.resolve = real, False, resolve

    def __setstate__(self, state: Any) -> None:
        if self.built or not isinstance(state, tuple):
            raise _Refused("an invalid numpy array state")
        self.built = True
        # The dtypes in it are stand-ins' (checked); no real dtype is ever on the pickle stack.
        self.real.__setstate__(
            tuple(self.resolve(s) if type(s) is list else _real_dtype(s) for s in state)
        )


def _real_dtype(obj: Any) -> Any:
    return obj.real if type(obj) is _DtypeStub else obj


def _real_dtypes(state: Any, depth: int = 0) -> Any:
    """A dtype state (tuples, dicts of fields) with its dtype stand-ins replaced."""
    if type(state) is _DtypeStub:
        return state.real
    if depth > 64:
        raise _Refused("a numpy dtype nested too deep")
    if isinstance(state, tuple):
        return tuple(_real_dtypes(s, depth + 1) for s in state)
    if isinstance(state, dict):
        return {k: _real_dtypes(v, depth + 1) for k, v in state.items()}
    return state


class _Resolver:
    """Swaps the stand-ins in a loaded object graph for the real objects, in place where the
    container is mutable (shared references stay shared)."""

    def __init__(self) -> None:
        self.memo: Dict[int, Any] = {}
        self.keep: list = []  # keeps the ids in memo valid

    def __call__(self, obj: Any) -> Any:
        t = type(obj)
        if t in _LEAVES:
            return obj
        key = id(obj)
        if key in self.memo:
            return self.memo[key]
        self.keep.append(obj)
        if t is _DtypeStub:
            out = obj.real
        elif t is _ArrayStub:
            out = obj.real
            self.memo[key] = out
            self(out)
        elif t is list:
            self.memo[key] = out = obj
            for i, item in enumerate(obj):
                new = self(item)
                if new is not item:
                    obj[i] = new
        elif t is dict or t is collections.OrderedDict:
            self.memo[key] = out = obj
            items = [(self(k), self(v)) for k, v in obj.items()]
            if any(a is not k or b is not v for (a, b), (k, v) in zip(items, obj.items())):
                obj.clear()
                obj.update(items)
        elif t is tuple:
            new = tuple(self(item) for item in obj)
            out = obj if all(a is b for a, b in zip(new, obj)) else new
        elif t is set or t is frozenset:
            new = [self(item) for item in obj]
            if all(a is b for a, b in zip(new, obj)):
                out = obj
            elif t is set:
                obj.clear()
                obj.update(new)
                out = obj
            else:
                out = frozenset(new)
        elif t is np.ndarray:
            out = obj
            self.memo[key] = obj
            if obj.dtype == object:
                for index in np.ndindex(obj.shape):
                    item = obj[index]
                    new = self(item)
                    if new is not item:
                        obj[index] = new
        else:
            out = obj
        self.memo[key] = out
        return out


_LEAVES = frozenset([int, float, bool, str, bytes, bytearray, complex, type(None)])


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: BinaryIO) -> None:
        super().__init__(file)
        self.resolve = _Resolver()
        self._funcs = {
            "dtype": _DtypeStub,
            "_reconstruct": self._reconstruct,
            "scalar": self._scalar,
            "_frombuffer": self._frombuffer,
        }

    def find_class(self, module: str, name: str) -> Any:
        key = (module, name)
        if key in _compat_pickle.NAME_MAPPING:  # Python 2 names, as pickle maps them
            key = _compat_pickle.NAME_MAPPING[key]
        elif module in _compat_pickle.IMPORT_MAPPING:
            key = (_compat_pickle.IMPORT_MAPPING[module], name)
        if key in ADMITTED:
            return ADMITTED[key]
        if key in _NUMPY_FUNCS:
            return self._funcs[_NUMPY_FUNCS[key]]
        raise _Refused(f"'{module}.{name}'")

    def _reconstruct(self, subtype: Any, shape: Any, dtype: Any) -> _ArrayStub:
        if subtype is not _NDARRAY:
            raise _Refused(f"'_reconstruct' of {type(subtype).__name__} (only numpy.ndarray)")
        if type(dtype) is not _DtypeStub and dtype not in (b"b", "b"):  # numpy passes b"b"
            raise _Refused(f"'_reconstruct' with the dtype {dtype!r:.40}")
        return _ArrayStub(_RECONSTRUCT(np.ndarray, shape, _real_dtype(dtype)), self.resolve)

    def _scalar(self, dtype: Any, *args: Any) -> Any:
        if type(dtype) is not _DtypeStub:
            raise _Refused(f"'scalar' of a {type(dtype).__name__} (expected a numpy dtype)")
        return _SCALAR(dtype.real, *args)

    def _frombuffer(self, buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
        if type(dtype) is not _DtypeStub:
            raise _Refused(f"'_frombuffer' of a {type(dtype).__name__} (expected a numpy dtype)")
        return _FROMBUFFER(buf, dtype.real, shape, order)


def safe_load(file_obj_or_path: Union[PathLike, BinaryIO], source: Optional[str] = None) -> Any:
    """The object in a pickle (a path or a binary file object), admitting only the types of
    info and prediction pickles (see the module docstring).

    `source` names the file in errors (default: the path, or the file object's name). Raises
    RefusedInputError (a ValueError) "<source>: refused to unpickle 'module.name' (...)" for
    anything else, before calling it, and ValueError "<source>: not a readable pickle ..." for
    truncated or corrupt input; FileNotFoundError if the path does not exist."""
    if isinstance(file_obj_or_path, (str, os.PathLike)):
        path = Path(file_obj_or_path)
        source = str(path) if source is None else source
        if not path.is_file():
            raise FileNotFoundError(f"{source}: pickle not found")
        with open(path, "rb") as f:
            return _load(f, source)
    if source is None:
        source = str(getattr(file_obj_or_path, "name", "<pickle>"))
    return _load(file_obj_or_path, source)


def dump_pickle_atomic(obj: Any, path: PathLike) -> None:
    """Pickles obj to path through a .tmp file renamed into place, so a killed run never leaves
    a truncated file where a cache reader would find it; creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(obj, f)
    tmp.replace(path)


def load_pickle(path: PathLike) -> Any:
    """`safe_load(path)`: the errors name the path."""
    return safe_load(path, str(path))


def loads(data: bytes, source: str = "<bytes>") -> Any:
    """`safe_load` of a bytes object."""
    return _load(io.BytesIO(data), source)


def _load(f: BinaryIO, source: str) -> Any:
    try:
        unpickler = _RestrictedUnpickler(f)
        return unpickler.resolve(unpickler.load())
    except _Refused as err:
        raise RefusedInputError(
            f"{source}: refused to unpickle {err} ({WHAT_IS_ADMITTED})"
        ) from None
    except _CORRUPT as err:
        raise ValueError(
            f"{source}: not a readable pickle (truncated or corrupt?): {type(err).__name__}: {err}"
        ) from None


_TORCH_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")


def load_checkpoint_file(path: PathLike, map_location: Any = "cpu") -> Any:
    """`torch.load(path, weights_only=True)`: tensors, dicts, lists, tuples, scalars and the
    types torch admits (optimizer state included), never code.

    A checkpoint holding anything else raises RefusedInputError (a ValueError) "<path>: refused
    to load the checkpoint: it holds 'module.name' ...", before it is called; a file that is not
    a torch checkpoint, or a zip record failing its CRC check, a ValueError naming the file and
    the record (``checkpoint_check.check_archive``); other failures (a truncated zip) propagate
    as torch raises them (RuntimeError, EOFError, ...) for the caller to name the file."""
    import torch  # lazily: the pickle readers above need no torch

    from .checkpoint_check import check_archive

    check_archive(path)  # a damaged record or a non-checkpoint file: one ValueError
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = _TORCH_GLOBAL.search(str(err))
        lines = [
            ln.strip()
            for ln in str(err).splitlines()
            if ln.strip() and not ln.startswith(("Weights only load failed", "Check the doc"))
        ]
        what = f"'{found.group(1)}'" if found else (lines[0] if lines else str(err))
        raise RefusedInputError(
            f"{path}: refused to load the checkpoint: it holds {what}, which weights-only loading "
            "does not admit (checkpoints may hold only tensors, dicts, lists, tuples, scalars and "
            "optimizer state)"
        ) from None
