"""Read ``torch.save`` checkpoints into numpy without importing torch.

Two on-disk formats exist (both are written by ``torch.save``):

* **zip** (torch >= 1.6 by default): a zip archive with one top-level folder ``<name>/``.
  ``<name>/data.pkl`` is the pickled object. Each tensor storage in it is a persistent id
  ``('storage', <storage class>, key, location, numel)``; its raw elements are the record
  ``<name>/data/<key>`` (``numel`` elements of the storage's type). ``<name>/byteorder``
  (``little`` or ``big``) gives the byte order when present, little-endian otherwise.
* **legacy** (torch < 1.6, or ``_use_new_zipfile_serialization=False``): consecutive pickles in
  one file -- the magic number ``0x1950a86a20f9469cfc6c``, the protocol version ``1001``, a
  ``sys_info`` dict (with ``little_endian``), the main pickle, whose storages are persistent ids
  ``('storage', <storage class>, root_key, location, numel, view_metadata)``, and the list of root
  storage keys. Then, for each key in that order, an int64 element count and the raw elements.

A tensor is rebuilt from ``(storage, storage_offset, size, stride)`` (all in elements) as a
C-contiguous numpy copy, so views into a shared or larger storage come out right.

Security: unpickling runs through a restricted ``Unpickler`` whose ``find_class`` resolves only an
explicit whitelist of globals (``_ALLOWED``) to our own harmless stand-ins; any other global
raises ``ValueError`` naming the file and the global, before anything is called. torch is never
imported.

What comes back: tensors and ``nn.Parameter`` become ``np.ndarray`` (bfloat16 as
``ml_dtypes.bfloat16`` when ml_dtypes -- a jax dependency -- is importable, else float32);
``OrderedDict`` becomes ``dict`` (a state dict's ``_metadata`` attribute is dropped);
``torch.Size`` becomes ``tuple``; ``torch.device`` becomes its string (``'cuda:0'``); a torch dtype
becomes the matching ``np.dtype``; ``argparse.Namespace`` becomes ``types.SimpleNamespace``.
"""

from __future__ import annotations

import io
import os
import pickle
import types
import zipfile
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

try:  # numpy >= 2 moved these; old pickles still name numpy.core.*
    from numpy._core import multiarray as _np_multiarray
    from numpy._core import numeric as _np_numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _np_multiarray
    from numpy.core import numeric as _np_numeric

try:
    import ml_dtypes as _ml_dtypes
except ImportError:  # pragma: no cover - ml_dtypes ships with jax
    _ml_dtypes = None

__all__ = ["load_torch_file", "load_state_dict", "count_parameters"]

_MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
_PROTOCOL_VERSION = 1001
# The magic number as every pickle protocol writes it, so that a foreign file is rejected by a
# byte comparison before any pickle opcode of it runs.
_MAGIC_PICKLES = tuple({pickle.dumps(_MAGIC_NUMBER, protocol=p) for p in range(6)})
_ZIP_MAGIC = b"PK\x03\x04"

# State-dict entries that are statistics, not parameters (BatchNorm running stats).
_NON_PARAMETER_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")


class _Element:
    """A torch element type: how its bytes look on disk (``wire``) and what numpy type we return."""

    __slots__ = ("name", "wire", "itemsize")

    def __init__(self, name: str, wire: str):
        self.name = name
        self.wire = np.dtype(wire)
        self.itemsize = self.wire.itemsize

    def decode(self, raw: bytes | memoryview, byteorder: str) -> np.ndarray:
        """Raw storage bytes -> 1-D native-endian array of the output dtype (a fresh copy)."""
        if len(raw) % self.itemsize:
            raise ValueError(f"{self.name} storage of {len(raw)} bytes is not whole elements")
        if self.name == "bool":  # any non-zero byte is True, as in torch
            return np.frombuffer(raw, dtype=np.uint8) != 0
        order = "<" if byteorder == "little" else ">"
        wire = self.wire.newbyteorder(order) if self.itemsize > 1 else self.wire
        arr = np.frombuffer(raw, dtype=wire).astype(self.wire.newbyteorder("="))
        if self.name == "bfloat16":  # bits are the top half of a float32
            if _ml_dtypes is not None:
                return arr.view(_ml_dtypes.bfloat16)
            return (arr.astype(np.uint32) << 16).view(np.float32)
        return arr

    @property
    def out_dtype(self) -> np.dtype:
        if self.name == "bfloat16":
            return np.dtype(_ml_dtypes.bfloat16) if _ml_dtypes is not None else np.dtype(np.float32)
        return self.wire


_ELEMENTS = {
    e.name: e
    for e in (
        _Element("float32", "f4"),
        _Element("float64", "f8"),
        _Element("float16", "f2"),
        _Element("bfloat16", "u2"),
        _Element("complex64", "c8"),
        _Element("complex128", "c16"),
        _Element("int64", "i8"),
        _Element("int32", "i4"),
        _Element("int16", "i2"),
        _Element("int8", "i1"),
        _Element("uint64", "u8"),
        _Element("uint32", "u4"),
        _Element("uint16", "u2"),
        _Element("uint8", "u1"),
        _Element("bool", "?"),
    )
}

# torch storage class name -> element type. UntypedStorage holds bytes.
_STORAGE_ELEMENTS = {
    "FloatStorage": "float32",
    "DoubleStorage": "float64",
    "HalfStorage": "float16",
    "BFloat16Storage": "bfloat16",
    "ComplexFloatStorage": "complex64",
    "ComplexDoubleStorage": "complex128",
    "LongStorage": "int64",
    "IntStorage": "int32",
    "ShortStorage": "int16",
    "CharStorage": "int8",
    "ByteStorage": "uint8",
    "BoolStorage": "bool",
    "UntypedStorage": "uint8",
}

# torch dtype attribute name (``torch.float32``, alias ``torch.float``, ...) -> element type.
_TORCH_DTYPES = {
    "float32": "float32", "float": "float32",
    "float64": "float64", "double": "float64",
    "float16": "float16", "half": "float16",
    "bfloat16": "bfloat16",
    "complex64": "complex64", "cfloat": "complex64",
    "complex128": "complex128", "cdouble": "complex128",
    "int64": "int64", "long": "int64",
    "int32": "int32", "int": "int32",
    "int16": "int16", "short": "int16",
    "int8": "int8",
    "uint64": "uint64", "uint32": "uint32", "uint16": "uint16",
    "uint8": "uint8",
    "bool": "bool",
}  # fmt: skip


class _StorageType:
    """Stand-in for a torch storage class such as ``torch.FloatStorage``: only its element matters."""

    __slots__ = ("name", "element")

    def __init__(self, name: str):
        self.name = name
        self.element = _ELEMENTS[_STORAGE_ELEMENTS[name]]


class _Storage:
    """One storage read from the file: its element type and raw bytes (``None`` while unknown).

    ``raw`` is ``None`` only during the first pass over a legacy file, where the main pickle is
    read before the storage bytes that follow it.
    """

    __slots__ = ("element", "numel", "raw", "byteorder", "_decoded")

    def __init__(self, element: _Element, numel: int, raw: bytes | memoryview | None, byteorder: str):
        self.element = element
        self.numel = numel
        self.raw = raw
        self.byteorder = byteorder
        self._decoded: dict[str, np.ndarray] = {}

    def array(self, element: _Element | None = None) -> np.ndarray | None:
        """The storage as a 1-D array of ``element`` (default: its own type); cached."""
        element = element or self.element
        if self.raw is None:
            return None
        if element.name not in self._decoded:
            self._decoded[element.name] = element.decode(self.raw, self.byteorder)
        return self._decoded[element.name]


class _TensorClass:
    """Stand-in for ``torch.Tensor`` / ``torch.nn.Parameter`` (passed to ``_rebuild_from_type_v2``)."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name


class _PickledOrderedDict(dict):
    """``collections.OrderedDict`` while unpickling: a dict that accepts pickle's BUILD (the
    ``_metadata`` attribute of a state dict). Replaced by a plain ``dict`` after loading."""


_PENDING = object()  # a tensor whose storage bytes are not read yet (legacy first pass)
_OBJECT = object()  # stands in for ``builtins.object`` (only as copyreg._reconstructor's base)


def _int_tuple(values: Any, what: str) -> tuple[int, ...]:
    if not isinstance(values, (tuple, list)) or not all(isinstance(v, int) for v in values):
        raise ValueError(f"tensor {what} must be a tuple of ints, got {values!r}")
    return tuple(int(v) for v in values)


def _tensor_from_storage(
    storage: Any, storage_offset: Any, size: Any, stride: Any, element: _Element | None = None
) -> np.ndarray | object:
    """``torch.as_strided(storage, size, stride, storage_offset)`` as a C-contiguous numpy copy.

    ``storage_offset`` and ``stride`` count elements, as in torch.
    """
    if not isinstance(storage, _Storage):
        raise ValueError(f"tensor storage is a {type(storage).__name__}, not a torch storage")
    if not isinstance(storage_offset, int) or storage_offset < 0:
        raise ValueError(f"tensor storage offset must be a non-negative int, got {storage_offset!r}")
    size_t = _int_tuple(size, "size")
    stride_t = _int_tuple(stride, "stride")
    if len(size_t) != len(stride_t):
        raise ValueError(f"tensor size {size_t} and stride {stride_t} differ in length")
    if min(size_t + stride_t, default=0) < 0:
        raise ValueError(f"tensor size {size_t} or stride {stride_t} is negative")
    flat = storage.array(element)
    if flat is None:
        return _PENDING
    if 0 in size_t:
        return np.empty(size_t, dtype=flat.dtype)
    last = storage_offset + sum((n - 1) * s for n, s in zip(size_t, stride_t))
    if last >= flat.size:
        raise ValueError(
            f"tensor (offset {storage_offset}, size {size_t}, stride {stride_t}) reaches element "
            f"{last}, past the end of its storage of {flat.size} elements"
        )
    view = np.lib.stride_tricks.as_strided(
        flat[storage_offset:],
        shape=size_t,
        strides=tuple(s * flat.itemsize for s in stride_t),
        writeable=False,
    )
    return np.array(view, order="C", copy=True)


# --- stand-ins for the whitelisted globals -----------------------------------------------------


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _tensor_from_storage(storage, storage_offset, size, stride)


def _rebuild_tensor_v2(
    storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None
):
    return _tensor_from_storage(storage, storage_offset, size, stride)


def _rebuild_tensor_v3(
    storage, storage_offset, size, stride, requires_grad, backward_hooks, dtype, metadata=None
):
    # v3 carries the tensor's dtype separately; the storage may be untyped bytes.
    if not isinstance(dtype, np.dtype) or _element_of_dtype(dtype) is None:
        raise ValueError(f"_rebuild_tensor_v3 got an unsupported dtype {dtype!r}")
    return _tensor_from_storage(storage, storage_offset, size, stride, _element_of_dtype(dtype))


def _rebuild_parameter(data, requires_grad, backward_hooks):
    return data


def _rebuild_parameter_with_state(data, requires_grad, backward_hooks, state):
    return data


def _rebuild_from_type_v2(func, new_type, args, state):
    # func was itself resolved through the whitelist; the subclass type and its state are dropped
    # (a numpy array carries no Python attributes).
    if not isinstance(new_type, _TensorClass):
        raise ValueError(f"_rebuild_from_type_v2 got an unsupported tensor type {new_type!r}")
    return func(*args)


def _rebuild_device_tensor_from_numpy(data, dtype, device, requires_grad):
    return np.array(data, order="C", copy=True)


def _torch_device(kind, index=None):
    return str(kind) if index is None else f"{kind}:{index}"


def _latin1_encode(text, encoding="latin1"):
    # Protocol-2 pickles store Python 3 bytes as _codecs.encode(str, 'latin1').
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise ValueError(f"_codecs.encode is only allowed for latin1 text, got encoding {encoding!r}")
    return text.encode("latin1")


def _reconstructor(cls, base, state):
    # copyreg._reconstructor, as protocol 0/1 pickles use it for plain objects (argparse.Namespace).
    if cls is not types.SimpleNamespace or base is not _OBJECT or state is not None:
        raise ValueError(f"copyreg._reconstructor is only allowed for argparse.Namespace, got {cls!r}")
    return types.SimpleNamespace()


def _element_of_dtype(dtype: np.dtype) -> _Element | None:
    for element in _ELEMENTS.values():
        if element.out_dtype == dtype and not (element.name == "bfloat16" and _ml_dtypes is None):
            return element
    return None


def _allowed_globals() -> dict[tuple[str, str], Any]:
    allowed: dict[tuple[str, str], Any] = {
        ("collections", "OrderedDict"): _PickledOrderedDict,
        ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch._utils", "_rebuild_tensor_v3"): _rebuild_tensor_v3,
        ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
        ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
        ("torch._utils", "_rebuild_device_tensor_from_numpy"): _rebuild_device_tensor_from_numpy,
        ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
        ("torch._tensor", "Tensor"): _TensorClass("Tensor"),
        ("torch", "Tensor"): _TensorClass("Tensor"),
        ("torch.nn.parameter", "Parameter"): _TensorClass("Parameter"),
        ("torch", "Size"): tuple,
        ("torch", "device"): _torch_device,
        ("argparse", "Namespace"): types.SimpleNamespace,
        ("copyreg", "_reconstructor"): _reconstructor,
        ("builtins", "object"): _OBJECT,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "complex"): complex,
        ("builtins", "bytearray"): bytearray,
        ("_codecs", "encode"): _latin1_encode,
        # numpy scalars and arrays (e.g. a best score saved as np.float64).
        ("numpy", "dtype"): np.dtype,
        ("numpy", "ndarray"): np.ndarray,
        ("numpy._core.multiarray", "scalar"): _np_multiarray.scalar,
        ("numpy._core.multiarray", "_reconstruct"): _np_multiarray._reconstruct,
        ("numpy._core.numeric", "_frombuffer"): _np_numeric._frombuffer,
    }
    for name in _STORAGE_ELEMENTS:
        allowed[("torch", name)] = _StorageType(name)
        allowed[("torch.cuda", name)] = _StorageType(name)  # pre-1.0 legacy files
    for name, element_name in _TORCH_DTYPES.items():
        if element_name == "bfloat16" and _ml_dtypes is None:
            continue  # no exact numpy type to stand for torch.bfloat16
        allowed[("torch", name)] = _ELEMENTS[element_name].out_dtype
    return allowed


_ALLOWED = _allowed_globals()
# Old module paths that name the same globals.
_MODULE_ALIASES = {
    "__builtin__": "builtins",
    "copy_reg": "copyreg",
    "torch.tensor": "torch._tensor",
    "numpy.core.multiarray": "numpy._core.multiarray",
    "numpy.core.numeric": "numpy._core.numeric",
}


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only whitelisted globals and hands persistent ids to a callback."""

    def __init__(self, file, persistent: Callable[[Any], Any] | None):
        super().__init__(file, encoding="utf-8")
        self._persistent = persistent

    def find_class(self, module: str, name: str) -> Any:
        module = _MODULE_ALIASES.get(module, module)
        try:
            return _ALLOWED[(module, name)]
        except (KeyError, TypeError):
            raise ValueError(
                f"the pickle references the global {module}.{name}, which is not on the whitelist "
                "(refused: unpickling it could run arbitrary code)"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        if self._persistent is None:
            raise ValueError(f"unexpected persistent id {pid!r} outside the main pickle")
        return self._persistent(pid)


def _unpickle(file, persistent: Callable[[Any], Any] | None = None) -> Any:
    return _RestrictedUnpickler(file, persistent).load()


def _to_plain(obj: Any, memo: dict[int, Any]) -> Any:
    """Replace the unpickling stand-ins (``_PickledOrderedDict``) by plain dicts, recursively."""
    if id(obj) in memo:
        return memo[id(obj)]
    if isinstance(obj, dict):
        out: Any = {}
        memo[id(obj)] = out
        for k, v in obj.items():
            out[k] = _to_plain(v, memo)
    elif isinstance(obj, list):
        out = []
        memo[id(obj)] = out
        out.extend(_to_plain(v, memo) for v in obj)
    elif isinstance(obj, tuple):
        out = tuple(_to_plain(v, memo) for v in obj)
        memo[id(obj)] = out
    elif isinstance(obj, types.SimpleNamespace):
        out = types.SimpleNamespace()
        memo[id(obj)] = out
        for k, v in vars(obj).items():
            setattr(out, k, _to_plain(v, memo))
    else:
        out = obj
    return out


def _storage_pid(pid: Any, n_fields: int) -> tuple:
    if not isinstance(pid, tuple) or not pid:
        raise ValueError(f"malformed persistent id {pid!r}")
    typename = pid[0].decode("ascii") if isinstance(pid[0], bytes) else pid[0]
    if typename == "module":
        raise ValueError("the file pickles a whole nn.Module; only tensors and containers are supported")
    if typename != "storage" or len(pid) != n_fields:
        raise ValueError(f"unknown persistent id {pid!r} (expected a {n_fields}-field storage id)")
    if not isinstance(pid[1], _StorageType):
        raise ValueError(f"persistent id names {pid[1]!r}, not a torch storage class")
    if not isinstance(pid[4], int) or pid[4] < 0:
        raise ValueError(f"persistent id has a bad element count {pid[4]!r}")
    return pid


def _load_zip(path: str) -> Any:
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        pickles = sorted(n for n in names if n.endswith("/data.pkl") and n.count("/") == 1)
        if len(pickles) != 1:
            raise ValueError(f"zip archive has {len(pickles)} '<name>/data.pkl' records, expected 1")
        prefix = pickles[0][: -len("data.pkl")]
        if prefix + "constants.pkl" in names:
            raise ValueError("this is a TorchScript archive (torch.jit.save), not a torch.save checkpoint")
        byteorder = "little"
        if prefix + "byteorder" in names:
            byteorder = zf.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if byteorder not in ("little", "big"):
                raise ValueError(f"unknown byte order {byteorder!r} in {prefix}byteorder")
        storages: dict[str, _Storage] = {}

        def persistent(pid: Any) -> _Storage:
            _, stype, key, _location, numel = _storage_pid(pid, 5)
            key = str(key)
            if key not in storages:
                record = f"{prefix}data/{key}"
                if record not in names:
                    raise ValueError(f"storage record {record} is missing")
                raw = zf.read(record)
                if len(raw) != numel * stype.element.itemsize:
                    raise ValueError(
                        f"storage record {record} has {len(raw)} bytes, expected {numel} x "
                        f"{stype.element.itemsize} ({stype.name})"
                    )
                storages[key] = _Storage(stype.element, numel, raw, byteorder)
            return storages[key]

        return _unpickle(io.BytesIO(zf.read(pickles[0])), persistent)


def _read_exact(f, n: int, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise ValueError(f"file ends inside {what} (wanted {n} bytes, got {len(data)}): truncated?")
    return data


def _load_legacy(f) -> Any:
    head = f.read(64)
    magic = next((m for m in _MAGIC_PICKLES if head.startswith(m)), None)
    if magic is None:
        if head.startswith(_ZIP_MAGIC):
            raise ValueError("zip archive is damaged or truncated (no readable central directory)")
        raise ValueError("not a torch checkpoint (neither a zip archive nor the legacy magic number)")
    f.seek(len(magic))
    protocol = _unpickle(f)
    if protocol != _PROTOCOL_VERSION:
        raise ValueError(f"unsupported legacy protocol version {protocol!r} (expected {_PROTOCOL_VERSION})")
    sys_info = _unpickle(f)
    if not isinstance(sys_info, dict):
        raise ValueError(f"legacy sys_info is a {type(sys_info).__name__}, not a dict")
    byteorder = "little" if sys_info.get("little_endian", True) else "big"
    main_start = f.tell()

    roots: dict[str, _Storage] = {}  # root key -> storage; bytes filled in after the first pass
    views: dict[str, _Storage] = {}

    def persistent(pid: Any) -> _Storage:
        _, stype, root_key, _location, numel, view = _storage_pid(pid, 6)
        root = roots.get(root_key)
        if root is None:
            root = roots[root_key] = _Storage(stype.element, numel, None, byteorder)
        if view is None:
            return root
        view_key, offset, view_numel = view
        if view_key not in views:
            if offset < 0 or view_numel < 0 or offset + view_numel > root.numel:
                raise ValueError(f"storage view {view!r} lies outside its root of {root.numel} elements")
            raw = None
            if root.raw is not None:
                size = root.element.itemsize
                raw = memoryview(root.raw)[offset * size : (offset + view_numel) * size]
            views[view_key] = _Storage(root.element, view_numel, raw, byteorder)
        return views[view_key]

    # First pass: learn every storage's element type and count (the bytes come after the pickle).
    _unpickle(f, persistent)
    keys = _unpickle(f)
    if not isinstance(keys, list):
        raise ValueError(f"legacy storage key list is a {type(keys).__name__}, not a list")
    raw_by_key: dict[str, bytes] = {}
    for key in keys:
        if key not in roots:
            raise ValueError(f"storage key {key!r} is listed but no tensor uses it")
        root = roots[key]
        header = _read_exact(f, 8, f"the element count of storage {key}")
        count = int.from_bytes(header, byteorder, signed=True)
        if count != root.numel:
            raise ValueError(f"storage {key} holds {count} elements, but the pickle says {root.numel}")
        raw_by_key[key] = _read_exact(f, count * root.element.itemsize, f"the data of storage {key}")
    missing = sorted(set(roots) - set(raw_by_key))
    if missing:
        raise ValueError(f"storages {missing[:5]} are used by tensors but not stored in the file")

    # Second pass: the same pickle again, now with every storage's bytes at hand.
    roots = {k: _Storage(r.element, r.numel, raw_by_key[k], byteorder) for k, r in roots.items()}
    views.clear()
    f.seek(main_start)
    return _unpickle(f, persistent)


def load_torch_file(path: str | os.PathLike) -> Any:
    """Unpickle a ``torch.save`` file (zip or legacy format) with every tensor as a numpy array.

    Args:
        path: the checkpoint file.

    Returns:
        The saved object. Each tensor is a C-contiguous ``np.ndarray`` copy with the tensor's
        dtype and shape (storage offset and strides applied); containers are plain Python
        (see the module docstring for the other conversions).

    Raises:
        ValueError: naming the file, when it is missing, truncated, not a torch checkpoint, or
            references a global outside the whitelist.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValueError(f"{path}: a folder, not a checkpoint file (give the .ckpt / .pth file itself)")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    try:
        if zipfile.is_zipfile(path):
            obj = _load_zip(path)
        else:
            with open(path, "rb") as f:
                obj = _load_legacy(f)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    except Exception as e:  # damaged pickles raise many kinds of errors (EOFError, KeyError, ...)
        reason = f"{type(e).__name__}: {e}"
        raise ValueError(f"{path}: truncated or damaged torch checkpoint ({reason})") from e
    return _to_plain(obj, {})


def load_state_dict(
    path: str | os.PathLike, *, key: str | None = None, strip_prefix: str = "module."
) -> dict[str, np.ndarray]:
    """The model state dict of a checkpoint, as ``{name: array}`` in file order.

    Args:
        path: a ``torch.save`` file.
        key: the top-level entry holding the state dict. By default ``'state_dict'``, else
            ``'model'``, when the top level is a dict that has it; else the top level itself.
        strip_prefix: removed from the start of every key that has it (``nn.DataParallel`` adds
            ``'module.'``); ``''`` keeps keys as stored.

    Raises:
        ValueError: naming the file, when the entry is missing or is not a dict of arrays, or
            when stripping makes two keys equal.
    """
    obj = load_torch_file(path)
    where = "the top level"
    if key is not None:
        if not isinstance(obj, dict) or key not in obj:
            raise ValueError(f"{os.fspath(path)}: no top-level entry {key!r}")
        obj, where = obj[key], f"entry {key!r}"
    elif isinstance(obj, dict):
        for candidate in ("state_dict", "model"):
            if isinstance(obj.get(candidate), dict):
                obj, where = obj[candidate], f"entry {candidate!r}"
                break
    if not isinstance(obj, dict):
        raise ValueError(f"{os.fspath(path)}: {where} is a {type(obj).__name__}, not a state dict")
    out: dict[str, np.ndarray] = {}
    for name, value in obj.items():
        if not isinstance(name, str) or not isinstance(value, np.ndarray):
            raise ValueError(f"{os.fspath(path)}: {where} holds {name!r}, which is not a named tensor")
        if strip_prefix and name.startswith(strip_prefix):
            name = name[len(strip_prefix) :]
        if name in out:
            raise ValueError(
                f"{os.fspath(path)}: key {name!r} appears twice after stripping {strip_prefix!r}"
            )
        out[name] = value
    return out


def count_parameters(state_dict: Mapping[str, np.ndarray]) -> int:
    """Number of learnable values: every entry (BatchNorm affine included) except BatchNorm's
    ``running_mean``, ``running_var`` and ``num_batches_tracked``."""
    return sum(
        int(np.size(value))
        for name, value in state_dict.items()
        if name.rsplit(".", 1)[-1] not in _NON_PARAMETER_SUFFIXES
    )
