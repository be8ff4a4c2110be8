"""Save and load fitted objects: one `.npz` (no pickle) plus JSON metadata, version and content hash.

File layout: every array of object `name` is stored under the key `name/<array key>`; the key
`__agbr__` holds the UTF-8 JSON header (format, package version, per-object class and metadata, the
caller's `meta`, and a sha256 over all arrays and the metadata). Objects are rebuilt only from classes
registered with `register_persistable`, so a file can never make us run code we did not write.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_open
from ..errors import ModelError
from ..npz import npz_problem

FORMAT = "agbr-rerun-objects/1"
_HEADER = "__agbr__"
_REGISTRY: dict[str, type] = {}


def register_persistable(cls: type) -> type:
    """Class decorator: allow `load_objects` to rebuild `cls` (it needs `get_state` / `from_state`)."""
    if not (callable(getattr(cls, "get_state", None)) and callable(getattr(cls, "from_state", None))):
        raise TypeError(f"{cls.__name__} needs get_state() and classmethod from_state(arrays, meta)")
    _REGISTRY[cls.__name__] = cls
    return cls


def _version() -> str:
    from .._version import __version__

    return __version__


def _digest(arrays: dict[str, np.ndarray], header: dict[str, Any]) -> str:
    h = hashlib.sha256(json.dumps(header, sort_keys=True).encode())
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_objects(path: str | os.PathLike[str], objects: dict[str, Any], meta: dict | None = None) -> Path:
    """Write `objects` (name -> registered object) to one `.npz` at `path`, atomically. Returns the path."""
    arrays: dict[str, np.ndarray] = {}
    entries: dict[str, Any] = {}
    for name, obj in objects.items():
        if not name or "/" in name or name == _HEADER:
            raise ModelError(f"{path}: invalid object name {name!r}")
        cls_name = type(obj).__name__
        if _REGISTRY.get(cls_name) is not type(obj):
            raise ModelError(f"{path}: {cls_name} is not a registered persistable class")
        state, obj_meta = obj.get_state()
        for key, value in state.items():
            value = np.asarray(value)
            if value.dtype.hasobject:
                raise ModelError(f"{path}: {name}/{key} is an object array; only plain arrays are stored")
            arrays[f"{name}/{key}"] = value
        entries[name] = {"class": cls_name, "meta": obj_meta, "arrays": sorted(state)}
    header = {"format": FORMAT, "version": _version(), "objects": entries, "meta": meta or {}}
    try:
        header_text = json.dumps({**header, "sha256": _digest(arrays, header)})
    except TypeError as exc:
        raise ModelError(f"{path}: metadata is not JSON-serialisable ({exc})") from exc
    arrays[_HEADER] = np.frombuffer(header_text.encode(), dtype=np.uint8)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON header of a saved file (checked like `load_objects`, without rebuilding objects)."""
    return _read(path)[1]


def _read(path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    try:
        if problem := npz_problem(path):
            raise ModelError(f"{path}: not a model file ({problem})")
        loaded = np.load(path, allow_pickle=False)
        with loaded as z:
            if _HEADER not in z.files:
                raise ModelError(f"{path}: not a model file (no {_HEADER} header)")
            arrays = {k: z[k] for k in z.files}
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ModelError(f"{path}: not a readable model file ({exc})") from exc
    except ValueError as exc:  # numpy refuses object arrays without pickle, or a corrupt .npy member
        raise ModelError(f"{path}: not a valid model file ({exc})") from exc
    try:
        header = json.loads(arrays.pop(_HEADER).tobytes().decode())
        stored_hash = header.pop("sha256")
        fmt, version, objects = header["format"], header["version"], header["objects"]
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
        raise ModelError(f"{path}: corrupt model header ({exc})") from exc
    if fmt != FORMAT:
        raise ModelError(f"{path}: unknown file format {fmt!r} (expected {FORMAT!r})")
    if version != _version():
        raise ModelError(
            f"{path}: written by agbr-rerun {version}, this is {_version()}; refit or use the matching version"
        )
    if _digest(arrays, header) != stored_hash:
        raise ModelError(f"{path}: content hash mismatch: the file was modified or damaged")
    if not isinstance(objects, dict):
        raise ModelError(f"{path}: corrupt model header (objects is not a mapping)")
    return arrays, header


def load_objects(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load every object saved by `save_objects`; raises `ModelError` for anything it cannot trust."""
    arrays, header = _read(path)
    out: dict[str, Any] = {}
    for name, entry in header["objects"].items():
        if not (
            isinstance(entry, dict)
            and isinstance(entry.get("arrays"), list)
            and all(isinstance(k, str) for k in entry["arrays"])
            and isinstance(entry.get("meta"), dict)
        ):
            raise ModelError(f"{path}: corrupt model header (object {name!r} is not a class, arrays and meta)")
        cls = _REGISTRY.get(entry.get("class"))
        if cls is None:
            raise ModelError(f"{path}: object {name!r} has unknown class {entry.get('class')!r}")
        state = {k: arrays[f"{name}/{k}"] for k in entry["arrays"] if f"{name}/{k}" in arrays}
        if len(state) != len(entry["arrays"]):
            raise ModelError(f"{path}: object {name!r} is missing arrays")
        try:
            out[name] = cls.from_state(state, entry["meta"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:  # ModelError included: name the file
            raise ModelError(f"{path}: cannot rebuild {name!r} ({cls.__name__}): {exc}") from exc
    return out
