"""The check every `.npz` loader makes first, so numpy never gets the chance to suggest unpickling."""

from __future__ import annotations

import os


def npz_problem(path: str | os.PathLike[str]) -> str | None:
    """Why `path` is not an `.npz` archive ("a bare .npy array", "not an .npz archive"), or None.

    Raises OSError when the file cannot be read.
    """
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic == b"\x93NUMPY":
        return "a bare .npy array"
    if not magic.startswith(b"PK"):  # np.load would try to unpickle it and suggest allow_pickle
        return "not an .npz archive"
    return None
