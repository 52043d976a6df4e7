"""Bounded reading of .npy / .npz arrays from users' files: sizes are checked from the header (or the
zip directory) before anything is allocated, so a hostile file costs bounded time and memory.

Why a module of its own: every array format (HumanML3D joints, 263 features, KIT, MDM, SMPL .npz)
needs the same three checks: the header says a numeric array of the expected shape, the data it
announces fits the file (a truncated file is an error, not a short read) and a cap (MAX_BYTES), and
the values are finite. `.npz` members are inflated only after the zip directory's uncompressed sizes
(and their sum) pass the cap: a zip bomb is refused from its directory.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.formats.registry import HEADER_ERRORS

#: Largest array a motion file may announce (bytes): 10 minutes of 52 SMPL-H joints at 120 fps in
#: float64 is ~90 MB; 512 MB leaves room and stays far below this machine's memory.
MAX_BYTES = 512 * 2 ** 20
#: Longest clip (frames) any position/feature reader accepts: 2 hours at 120 fps.
MAX_FRAMES = 864_000
NUMERIC_KINDS = "fiu"  # float, signed, unsigned integer dtypes


def npy_header_of(f, path: Path) -> tuple[tuple[int, ...], np.dtype, bool]:
    """(shape, dtype, fortran_order) from an open .npy stream, InputError if it has no valid header."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unknown .npy version {version}")
    except HEADER_ERRORS as exc:
        raise InputError(f"not a readable .npy file ({exc}); expected a NumPy array file", path) from None
    return tuple(int(s) for s in shape), dtype, bool(fortran)


def _check_numeric(shape: Sequence[int], dtype: np.dtype, path: Path, what: str) -> None:
    if dtype.hasobject or dtype.fields is not None or dtype.kind not in NUMERIC_KINDS:
        raise InputError(f"holds a .npy of dtype {dtype} (shape {list(shape)}); expected a float array {what}", path)
    n = int(np.prod(shape, dtype=np.float64)) if shape else 1
    if n * dtype.itemsize > MAX_BYTES:
        raise InputError(f"announces an array of shape {list(shape)} ({n * dtype.itemsize / 2**20:.0f} MiB), "
                         f"beyond the {MAX_BYTES // 2**20} MiB limit for a motion file", path)


def read_npy(path: Path, check_shape: Callable[[tuple[int, ...]], str | None], what: str) -> np.ndarray:
    """A numeric .npy as float64, after `check_shape(shape)` (returns an error phrase or None) and the
    size cap; InputError (naming the file, what was found and `what` was expected) otherwise."""
    path = Path(path)
    try:
        size = path.stat().st_size
        f = open(path, "rb")
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", path) from None
    with f:
        shape, dtype, fortran = npy_header_of(f, path)
        if dtype.hasobject:
            raise InputError(f"holds a pickled object array (shape {list(shape)}); expected {what} "
                             "(an MDM results.npy? use format mdm)", path)
        bad = check_shape(shape)
        if bad:
            raise InputError(f"found a .npy array of shape {list(shape)}, dtype {dtype}: {bad}; expected {what}", path)
        _check_numeric(shape, dtype, path, what)
        need = int(np.prod(shape)) * dtype.itemsize
        if size - f.tell() < need:
            raise InputError(f"is truncated: its header announces {list(shape)} {dtype} ({need} bytes of data) "
                             f"but {size - f.tell()} bytes follow", path)
        data = np.fromfile(f, dtype=dtype, count=int(np.prod(shape)))
    arr = data.reshape(shape, order="F" if fortran else "C").astype(np.float64)
    return require_finite(arr, path, what)


def require_finite(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        idx = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(f"holds NaN or infinity (first at index {idx.tolist()}); expected finite {what}", path)
    if arr.size and np.abs(arr).max() > 1e7:
        raise InputError(f"holds values up to {np.abs(arr).max():.3g}; expected {what} (|x| <= 1e7)", path)
    return arr


def check_npz(path: Path, max_bytes: int = MAX_BYTES) -> list[str]:
    """The member names of an .npz after its zip directory passes the size cap (each member's and the
    total uncompressed size, and a compression ratio a real array never needs). InputError otherwise."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise InputError(f"not a readable .npz (zip) file ({exc})", path) from None
    if len(infos) > 10_000:
        raise InputError(f"holds {len(infos)} members; expected a motion .npz of a few arrays", path)
    total = 0
    for info in infos:
        total += info.file_size
        if info.file_size > max_bytes or total > max_bytes:
            raise InputError(f"member {info.filename!r} inflates to {info.file_size / 2**20:.0f} MiB (total "
                             f"{total / 2**20:.0f} MiB), beyond the {max_bytes // 2**20} MiB limit for a motion "
                             "file", path)
        if info.compress_size and info.file_size > 1_000_000 and info.file_size / info.compress_size > 1000:
            raise InputError(f"member {info.filename!r} has a compression ratio of "
                             f"{info.file_size / info.compress_size:.0f}:1 (a zip bomb?); refused", path)
    return [i.filename for i in infos]


def frames_ok(T: int) -> str | None:
    """An error phrase for a frame count outside 1..MAX_FRAMES, else None."""
    if T < 1:
        return "it has no frames"
    if T > MAX_FRAMES:
        return f"{T} frames is beyond the {MAX_FRAMES} accepted"
    return None
