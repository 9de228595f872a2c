"""Per-frame predictions in one HDF5 file (``predictions.h5``), written as frames arrive.

Layout (N frames; every per-frame dataset is chunked one frame per chunk, shuffle + gzip)::

    /disparity      (N, H, W)     float32  px at the image resolution
    /depth          (N, H, W)     float32  m
    /sceneflow      (N, H, W, 3)  float32  m, frame t -> t+1, camera axes (x right, y down, z forward)
    /optical_flow   (N, H, W, 2)  float32  px, frame t -> t+1
    /valid          (N, H, W)     bool     pixels where the estimates are defined (when written)
    /frame_names    (N,)          str      source frame of each row
    /image_size     (N, 2)        int32    (H, W) of each row (rows of smaller frames are NaN-padded)
    /GROUP/NAME     (M, ...)      any      row tables (``append_rows``): e.g. ``mmsf infer``'s ``motion``
                                           (one row per frame) and ``regions`` (one row per moving region)
    attributes: format, format_version, units (JSON), plus whatever the writer was given
                (intrinsics, baseline, network_hw, checkpoint, checkpoint_sha256, preset, mmsf_version, ...)

Which datasets exist is decided by the first appended frame: every array-valued key becomes a dataset
(float32; bool and int32 maps keep their type), a str becomes a string dataset, an int an int64 dataset.
Tables: each ``append_rows`` call adds rows (possibly none) to every column. Reading needs nothing but
h5py::

    import h5py
    with h5py.File("predictions.h5", "r") as f:
        depth = f["depth"][0]                   # (H, W) metres, first frame
        names = f["frame_names"].asstr()[:]     # source frames
        k = f.attrs["intrinsics"]               # (3, 3) at the image resolution

Crash safety: the writer works on a temporary file next to the target (``.NAME.<pid>.<origin>.<random>.tmp``,
``mmsf.utils.liveness``), flushes after every frame and renames it to the final name in ``close()``. A run
killed midway therefore leaves no file under the final name (and a temporary file with the frames
completed so far); the next writer of that name removes the temporary files whose process is provably
gone (same host, boot and PID namespace), never one of a live or foreign writer.

Speed: each frame's chunks are compressed with ``zlib`` in a thread pool (zlib releases the GIL) and
written with ``write_direct_chunk``; the bytes are exactly what HDF5's own shuffle + deflate filters
produce, so any HDF5 reader decodes them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import tempfile
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mmsf.utils.liveness import holder_is_gone, holder_token
from mmsf.utils.signals import sigterm_deferred
from mmsf.utils.threads import usable_cores

log = logging.getLogger(__name__)

FORMAT = "mmsf-predictions"
FORMAT_VERSION = 1
UNITS = {
    "disparity": "px",
    "disparity_next": "px",
    "depth": "m",
    "sceneflow": "m",
    "optical_flow": "px",
    "valid": "bool",
}
NAMES_KEY = "frame_names"
SIZE_KEY = "image_size"
_SCALAR_CHUNK = 1024


def _attr_value(name: str, value: Any):
    """HDF5 attribute value for a Python / numpy value; dicts and lists of str go in as JSON text."""
    if value is None:
        return "null"
    if isinstance(value, (dict, tuple, list)):
        array = np.asarray(value) if not isinstance(value, dict) else None
        if array is not None and array.dtype.kind in "biuf":
            return array
        return json.dumps(value, sort_keys=True)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (str, bool, int, float, np.ndarray, np.generic)):
        return value
    raise TypeError(f"attribute {name!r}: cannot store a {type(value).__name__} in HDF5")


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of killed writers of ``path`` (``.NAME.<pid>.<origin>.*.tmp`` whose
    holder is gone, ``holder_is_gone``); returns what was removed."""
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}\.(\d+)\.([0-9a-f]{{12}})\.[^/]*\.tmp")
    removed = []
    with contextlib.suppress(FileNotFoundError):
        for entry in path.parent.iterdir():
            match = pattern.fullmatch(entry.name)
            if match and holder_is_gone(int(match.group(1)), match.group(2)):
                with contextlib.suppress(FileNotFoundError):
                    entry.unlink()
                    removed.append(entry)
                    log.info("%s: removed the temporary file of a killed run", entry)
    return removed


def _shuffle_deflate(array: np.ndarray, level: int) -> bytes:
    """Bytes of HDF5's shuffle filter followed by deflate (zlib format) on ``array``'s raw chunk."""
    data = np.ascontiguousarray(array)
    size = data.dtype.itemsize
    raw = data.view(np.uint8).reshape(-1, size).T.tobytes() if size > 1 else data.tobytes()
    return zlib.compress(raw, level)


class PredictionWriter:
    """Append per-frame predictions to ``path`` (see the module docstring for the layout).

    ``attrs``: file attributes, set at once (``update_attrs`` adds more before ``close``).
    ``compression``: "gzip" (shuffle + deflate at ``compression_level`` 0-9, readable by any HDF5 reader),
    "lzf" (h5py's own filter: ~2x faster, readable wherever h5py is) or None (uncompressed, fastest).
    ``threads``: gzip compression threads per frame (None: the CPUs this process may use minus one for
    the caller, at least 1 and at most 4: on 2 cores more threads take the CPU from the network's thread
    instead of using a free one). Use as a context manager, or call ``close()`` (keeps
    the file) / ``abort()`` (removes the temporary file); leaving the block with an exception aborts.
    """

    def __init__(self, path: str | os.PathLike, *, attrs: dict | None = None, compression_level: int = 1,
                 threads: int | None = None, compression: str | None = "gzip") -> None:
        if not 0 <= compression_level <= 9:
            raise ValueError(f"compression_level must be 0..9, got {compression_level}")
        if compression not in ("gzip", "lzf", None):
            raise ValueError(f"compression must be 'gzip', 'lzf' or None, got {compression!r}")
        self._compression = compression
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(self.path)
        self._level = compression_level
        if threads is None:
            threads = min(4, max(1, usable_cores() - 1))
        self._pool = ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="h5io")
        self._file = None
        self._keys: dict[str, str] | None = None  # dataset name -> "array" | "str" | "int"
        self._datasets: dict[str, h5py.Dataset] = {}  # open handles (a lookup by name costs ~30 us)
        self._hw: tuple[int, int] | None = None  # frame size of the chunks
        self._dtypes: dict[str, np.dtype] = {}  # stored dtype of each map
        self._tables: dict[str, dict[str, h5py.Dataset]] = {}  # append_rows: group -> column datasets
        self.frames = 0
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.{holder_token()}.", suffix=".tmp",
                                   dir=self.path.parent)
        self.tmp_path = Path(tmp)
        try:  # an error or signal before the caller holds the writer must not leave the file behind
            os.close(fd)
            with sigterm_deferred():
                self._file = h5py.File(self.tmp_path, "w")
                self._file.attrs["format"] = FORMAT
                self._file.attrs["format_version"] = FORMAT_VERSION
                self.update_attrs(attrs or {})
        except BaseException:
            self.abort()
            raise

    # -- public API -------------------------------------------------------------------------------------
    def update_attrs(self, attrs: dict) -> None:
        self._check_open()
        with sigterm_deferred():  # a SIGTERM inside h5py's attribute write would come out as a TypeError
            for name, value in attrs.items():
                self._file.attrs[name] = _attr_value(name, value)

    def append(self, frame: dict[str, Any]) -> int:
        """Write one frame: arrays ``(H, W, ...)`` (same keys and trailing shape every frame), plus
        optional str/int entries and ``frame_names`` (str). Flushed before returning; returns its row."""
        self._check_open()
        if self._keys is None:
            self._create(frame)
        if set(frame) != set(self._keys):
            raise ValueError(f"{self.path}: frame {self.frames} has keys {sorted(frame)}, "
                             f"the file was started with {sorted(self._keys)}")
        row = self.frames
        arrays = {k: np.asarray(v) for k, v in frame.items() if self._keys[k] == "array"}
        hw = self._frame_hw(arrays, row)
        compressed = {}
        if hw == self._hw and self._compression == "gzip":  # full chunk: compress in the pool, write as is
            typed = [a.astype(self._dtypes[k], copy=False) for k, a in arrays.items()]
            compressed = dict(zip(arrays, self._pool.map(lambda a: _shuffle_deflate(a, self._level), typed)))
        for name, kind in self._keys.items():
            ds = self._datasets[name]
            ds.resize(row + 1, axis=0)
            if kind == "array":
                self._write_array(ds, row, arrays[name], hw, compressed.get(name))
            else:
                ds[row] = frame[name]
        self._datasets[SIZE_KEY].resize(row + 1, axis=0)
        self._datasets[SIZE_KEY][row] = hw
        self.frames = row + 1
        self._file.flush()
        return row

    def append_rows(self, group: str, columns: dict[str, Any]) -> int:
        """Add rows to the table ``group`` (HDF5 datasets ``group/NAME``): every column an array of the
        same length M along axis 0 (M may be 0), the same columns and trailing shapes every call; str
        columns are lists of str. Returns the table's row count before the call. Flushed."""
        self._check_open()
        arrays = {}
        for name, value in columns.items():
            if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
                arrays[name] = np.asarray(value, dtype=object).reshape(len(value))
            else:
                arrays[name] = np.asarray(value)
        lengths = {name: (a.shape[0] if a.ndim else -1) for name, a in arrays.items()}
        if len(set(lengths.values())) != 1 or -1 in lengths.values():
            raise ValueError(f"{self.path}: table {group!r} columns need one common length, got {lengths}")
        m = next(iter(lengths.values()))
        table = self._tables.get(group)
        if table is None:
            grp = self._file.require_group(group)
            table = {}
            for name, a in arrays.items():
                dtype = h5py.string_dtype() if a.dtype == object else a.dtype
                table[name] = grp.create_dataset(name, shape=(0, *a.shape[1:]), maxshape=(None, *a.shape[1:]),
                                                 dtype=dtype, chunks=(_SCALAR_CHUNK, *a.shape[1:]))
            self._tables[group] = table
        if set(arrays) != set(table):
            raise ValueError(f"{self.path}: table {group!r} got columns {sorted(arrays)}, it was started "
                             f"with {sorted(table)}")
        start = next(iter(table.values())).shape[0]
        for name, a in arrays.items():
            ds = table[name]
            if a.shape[1:] != ds.shape[1:]:
                raise ValueError(f"{self.path}: table {group!r} column {name!r} has rows of shape "
                                 f"{a.shape[1:]}, expected {ds.shape[1:]}")
            ds.resize(start + m, axis=0)
            if m:
                ds[start:] = a
        self._file.flush()
        return start

    def close(self) -> Path:
        """Finish the file, fsync it and rename it to the final name. Returns the final path."""
        self._check_open()
        self._datasets, self._tables = {}, {}
        self._file.close()
        self._file = None
        self._pool.shutdown()
        with open(self.tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(self.tmp_path, 0o666 & ~mask)
        os.replace(self.tmp_path, self.path)
        return self.path

    def abort(self) -> None:
        """Drop the temporary file (nothing appears under the final name)."""
        if self._file is not None:
            self._datasets, self._tables = {}, {}
            with contextlib.suppress(Exception):
                self._file.close()
            self._file = None
        self._pool.shutdown()
        with contextlib.suppress(FileNotFoundError):
            self.tmp_path.unlink()

    def __enter__(self) -> PredictionWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- internals --------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: the prediction writer is closed")

    def _frame_hw(self, arrays: dict[str, np.ndarray], row: int) -> tuple[int, int]:
        sizes = {k: tuple(a.shape[:2]) for k, a in arrays.items()}
        hw = next(iter(sizes.values()))
        for name, array in arrays.items():
            ds = self._datasets[name]
            if sizes[name] != hw or array.shape[2:] != ds.shape[3:]:
                raise ValueError(f"{self.path}: frame {row} {name!r} has shape {array.shape}; expected "
                                 f"{hw + tuple(ds.shape[3:])} like the frame's other maps and earlier frames")
        return hw

    def _create(self, frame: dict[str, Any]) -> None:
        keys: dict[str, str] = {}
        units = {}
        for name, value in frame.items():
            if name == SIZE_KEY:
                raise ValueError(f"{self.path}: {SIZE_KEY!r} is written by the writer itself")
            if isinstance(value, str):
                keys[name] = "str"
                self._file.create_dataset(name, shape=(0,), maxshape=(None,), dtype=h5py.string_dtype(),
                                          chunks=(_SCALAR_CHUNK,))
            elif isinstance(value, (int, np.integer)):
                keys[name] = "int"
                self._file.create_dataset(name, shape=(0,), maxshape=(None,), dtype=np.int64,
                                          chunks=(_SCALAR_CHUNK,))
            else:
                array = np.asarray(value)
                if array.ndim < 2:
                    raise ValueError(f"{self.path}: {name!r} must be a map (H, W, ...), "
                                     f"got shape {array.shape}")
                # bool masks and int32 label maps keep their type; everything else is stored as float32
                dtype = array.dtype.type if array.dtype in (np.bool_, np.int32) else np.float32
                if array.dtype.kind not in "bfiu":
                    raise ValueError(f"{self.path}: {name!r} has dtype {array.dtype}, expected numbers")
                keys[name] = "array"
                self._dtypes[name] = np.dtype(dtype)
                self._hw = self._hw or tuple(array.shape[:2])
                self._file.create_dataset(
                    name, shape=(0, *array.shape), maxshape=(None, None, None, *array.shape[2:]),
                    dtype=dtype, chunks=(1, *array.shape), shuffle=self._compression == "gzip",
                    compression=self._compression,
                    compression_opts=self._level if self._compression == "gzip" else None,
                    fillvalue=False if dtype == np.bool_ else 0 if dtype == np.int32 else np.nan)
                if name in UNITS:
                    self._file[name].attrs["units"] = UNITS[name]
                    units[name] = UNITS[name]
        if not any(kind == "array" for kind in keys.values()):
            raise ValueError(f"{self.path}: a frame needs at least one map, got keys {sorted(frame)}")
        self._file.create_dataset(SIZE_KEY, shape=(0, 2), maxshape=(None, 2), dtype=np.int32,
                                  chunks=(_SCALAR_CHUNK, 2))
        self._file.attrs["units"] = json.dumps(units, sort_keys=True)
        self._keys = keys
        self._datasets = {name: self._file[name] for name in (*keys, SIZE_KEY)}

    def _write_array(self, ds, row: int, array: np.ndarray, hw: tuple[int, int], chunk: bytes | None) -> None:
        if chunk is not None:
            ds.id.write_direct_chunk((row,) + (0,) * (ds.ndim - 1), chunk)
            return
        # a frame of another size: grow the map axes if needed (padding keeps the fill value) and write
        # through h5py's own filter pipeline
        grow = [max(a, b) for a, b in zip(ds.shape[1:3], hw)]
        if tuple(grow) != tuple(ds.shape[1:3]):
            ds.resize((ds.shape[0], *grow, *ds.shape[3:]))
        ds[row, : hw[0], : hw[1]] = array


class PredictionReader:
    """Read a ``predictions.h5``: ``attrs`` (dict, JSON attributes decoded), ``len()``, ``reader[i]`` →
    dict of the frame's maps cropped to its image size, plus its str/int entries."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such predictions file")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise ValueError(f"{self.path}: not a readable HDF5 file ({exc})") from None
        if self._file.attrs.get("format") != FORMAT:
            self._file.close()
            raise ValueError(f"{self.path}: not an mmsf predictions file (attribute format != {FORMAT!r})")
        self.attrs = {k: _decode_attr(v) for k, v in self._file.attrs.items()}
        self.keys = [k for k in self._file if k != SIZE_KEY and isinstance(self._file[k], h5py.Dataset)]
        self.tables = [k for k in self._file if isinstance(self._file[k], h5py.Group)]

    def __len__(self) -> int:
        return int(self._file[SIZE_KEY].shape[0]) if SIZE_KEY in self._file else 0

    def __getitem__(self, index: int) -> dict[str, Any]:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"{self.path}: frame {index} out of range ({n} frames)")
        h, w = (int(v) for v in self._file[SIZE_KEY][index])
        out: dict[str, Any] = {}
        for name in self.keys:
            ds = self._file[name]
            if ds.ndim >= 3:
                out[name] = ds[index, :h, :w]
            elif ds.dtype.kind == "O":
                out[name] = ds.asstr()[index]
            else:
                out[name] = ds[index].item()
        return out

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def table(self, group: str, rows: slice | np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The columns of the table ``group`` (``PredictionWriter.append_rows``), all rows or ``rows``;
        str columns decoded."""
        if group not in self.tables:
            raise KeyError(f"{self.path}: no table {group!r} (tables: {self.tables})")
        out = {}
        for name, ds in self._file[group].items():
            data = ds.asstr() if ds.dtype.kind == "O" else ds
            out[name] = np.asarray(data[:] if rows is None else data[rows])
        return out

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> PredictionReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _decode_attr(value):
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, str) and (value[:1] in "{[" or value == "null"):
        with contextlib.suppress(ValueError):
            return json.loads(value)
    return value


def open_predictions(path: str | os.PathLike) -> PredictionReader:
    """Open a predictions file for reading (errors name the file)."""
    return PredictionReader(path)
