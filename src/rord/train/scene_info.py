"""MegaDepth scene info: the pickle-free format training reads, and the one-time conversion from D2-Net's.

D2-Net's ``scene_info/<scene>.npz`` files (written by its ``preprocess_scene.py``) keep image paths,
intrinsics and poses in *object* arrays — Python pickles inside the .npz — because unregistered images
hold ``None``. Unpickling runs whatever code a file names, so ``rord train`` never unpickles: it reads
only the format below, with ``np.load(allow_pickle=False)``, and refuses anything else.

``convert_scene_info`` (``rord convert-megadepth SRC DST``) turns D2-Net's files into that format, once.
It reads their object arrays with a restricted unpickler that can build nothing but numpy arrays and
scalars, strings, numbers, None, lists, tuples and dicts: any other global a pickle names (a function,
a class, ``os.system``) is refused before anything is called, so a crafted file fails to convert and runs
nothing. It reads only the six fields training needs (D2-Net's ``points3D_id_to_2D`` & co. are skipped).

The pickle-free format: a plain .npz without object arrays, for N images,

====================  =====================================================================
``rord_scene_info``   int64 scalar: format version (1)
``image_paths``       N unicode strings, relative to the MegaDepth root; ``""``: unregistered
``depth_paths``       N unicode strings (HDF5 depth maps, dataset ``depth``); ``""``: unregistered
``intrinsics``        N×3×3 float64 (NaN rows for unregistered images)
``poses``             N×4×4 float64, world→camera (NaN for unregistered images)
``overlap_matrix``    N×N float64
``scale_ratio_matrix`` N×N float64
====================  =====================================================================
"""

from __future__ import annotations

import ast
import io
import pickle
import struct
import zipfile
from pathlib import Path, PurePosixPath

import numpy as np

from rord.conf import atomic_write_bytes
from rord.errors import RordError

try:  # numpy >= 2 names its pickling helpers numpy._core; 1.x: numpy.core
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray

SCENE_KEYS = (
    "image_paths",
    "depth_paths",
    "intrinsics",
    "poses",
    "overlap_matrix",
    "scale_ratio_matrix",
)
FORMAT_KEY = "rord_scene_info"
FORMAT_VERSION = 1
CONVERT_HINT = (
    "training never unpickles: convert files you trust once with "
    "`rord convert-megadepth SRC DST` (see its --help)"
)

# the only globals the conversion's unpickler resolves: what numpy's own pickles of arrays need
_ARRAY_GLOBALS = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
}
MAX_HEADER = 1 << 16  # bytes of a .npy member's header (numpy writes < 10 kB)


class _ArraysOnly(pickle.Unpickler):
    """Builds numpy arrays of plain Python values; refuses every other global."""

    def find_class(self, module: str, name: str):  # noqa: ANN201 - pickle's signature
        try:
            return _ARRAY_GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"it names {module}.{name}, which is not part of a numpy array "
                "(a crafted file? nothing was run)"
            ) from None

    def persistent_load(self, pid):  # noqa: ANN001, ANN201
        raise pickle.UnpicklingError("it holds persistent references")


def _npy_header(fp) -> dict:
    """The header dict of a .npy stream (left at the start of the data), parsed as a literal."""
    major, _ = np.lib.format.read_magic(fp)
    size = 2 if major == 1 else 4
    raw = fp.read(size)
    if len(raw) != size:
        raise ValueError("truncated .npy header")
    (n,) = struct.unpack("<H" if size == 2 else "<I", raw)
    if n > MAX_HEADER:
        raise ValueError(f".npy header of {n} bytes")
    header = ast.literal_eval(fp.read(n).decode("utf8" if major >= 3 else "latin1"))
    if not isinstance(header, dict) or not {"descr", "shape", "fortran_order"} <= set(header):
        raise ValueError("not a .npy header")
    return header


def _read_member(zf: zipfile.ZipFile, member: str, where: str) -> np.ndarray:
    """One array of a D2-Net .npz: plain arrays as numpy reads them, object arrays restricted."""
    with zf.open(member) as fp:
        try:
            header = _npy_header(fp)
            dtype = np.lib.format.descr_to_dtype(header["descr"])
        except Exception as e:  # noqa: BLE001 - any malformed header is a bad file
            raise RordError(
                f"{where}: {member} is not a readable .npy array ({_line(e)})"
            ) from None
        if dtype.hasobject:
            try:
                arr = _ArraysOnly(fp).load()
            except Exception as e:  # noqa: BLE001 - a refused or broken pickle, of any kind
                raise RordError(f"{where}: refused to unpickle {member}: {_line(e)}") from None
            try:
                ok = isinstance(arr, np.ndarray) and arr.shape == tuple(header["shape"])
            except TypeError:
                ok = False
            if not ok:
                raise RordError(f"{where}: {member} is not the array its header announces")
            return arr
    with zf.open(member) as fp:
        return np.lib.format.read_array(fp, allow_pickle=False, max_header_size=MAX_HEADER)


def _path_list(values, where: str, key: str) -> list[str]:
    out = []
    for i, v in enumerate(np.asarray(values, dtype=object).reshape(-1)):
        if v is None:
            v = ""
        elif isinstance(v, bytes | np.bytes_):
            v = bytes(v).decode("utf8", "replace")
        elif isinstance(v, str | np.str_):
            v = str(v)
        else:
            raise RordError(f"{where}: {key}[{i}] is a {type(v).__name__}, not a path or None")
        out.append("" if v == "None" else v)
    return out


def _matrices(values, n: int, m: int, registered: np.ndarray, where: str, key: str) -> np.ndarray:
    out = np.full((n, m, m), np.nan)
    if not isinstance(values, np.ndarray) or values.ndim == 0 or len(values) != n:
        raise RordError(f"{where}: {key} must hold one {m}×{m} matrix per image ({n})")
    for i in range(n):
        v = values[i]
        if v is None:
            if registered[i]:
                raise RordError(f"{where}: image {i} has a path but no {key}")
            continue
        try:
            out[i] = np.asarray(v, np.float64).reshape(m, m)
        except (TypeError, ValueError):
            raise RordError(f"{where}: {key}[{i}] is not a {m}×{m} matrix") from None
    return out


def read_d2net_scene_info(path: str | Path) -> dict[str, np.ndarray]:
    """A D2-Net scene info .npz (object arrays allowed, read restricted) → the pickle-free arrays."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"scene info not found: {p}")
    try:
        with zipfile.ZipFile(p) as zf:
            members = {n[:-4]: n for n in zf.namelist() if n.endswith(".npy")}
            missing = [k for k in SCENE_KEYS if k not in members]
            if missing:
                raise RordError(f"scene info {p} lacks {', '.join(missing)}")
            raw = {k: _read_member(zf, members[k], str(p)) for k in SCENE_KEYS}
    except (OSError, ValueError, EOFError, MemoryError, zipfile.BadZipFile) as e:
        raise RordError(f"cannot read scene info {p}: {_line(e)}") from None
    images = _path_list(raw["image_paths"], str(p), "image_paths")
    depths = _path_list(raw["depth_paths"], str(p), "depth_paths")
    n = len(images)
    if len(depths) != n:
        raise RordError(f"scene info {p}: {n} image paths but {len(depths)} depth paths")
    registered = np.array([bool(a and b) for a, b in zip(images, depths)], bool)
    info = {
        FORMAT_KEY: np.array(FORMAT_VERSION, np.int64),
        "image_paths": np.array(images, dtype=str),
        "depth_paths": np.array(depths, dtype=str),
        "intrinsics": _matrices(raw["intrinsics"], n, 3, registered, str(p), "intrinsics"),
        "poses": _matrices(raw["poses"], n, 4, registered, str(p), "poses"),
    }
    for k in ("overlap_matrix", "scale_ratio_matrix"):
        try:
            info[k] = np.asarray(raw[k], np.float64)
        except (TypeError, ValueError):
            raise RordError(f"scene info {p}: {k} is not numeric") from None
    check_scene_info(info, str(p))
    return info


def write_scene_info(path: str | Path, info: dict[str, np.ndarray]) -> None:
    """Write the pickle-free format atomically (checked first)."""
    check_scene_info(info, str(path))
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(info[k]) for k in (FORMAT_KEY, *SCENE_KEYS)})
    atomic_write_bytes(path, buf.getvalue())


def check_scene_info(info: dict, where: str) -> None:
    """Shapes, dtypes and paths of the pickle-free format (RordError naming the field)."""
    for k in ("image_paths", "depth_paths"):
        a = info[k]
        if a.ndim != 1 or a.dtype.kind not in "US":
            raise RordError(f"scene info {where}: {k} must be a list of strings, not {a.dtype}")
    n = len(info["image_paths"])
    shapes = {
        "depth_paths": (n,),
        "intrinsics": (n, 3, 3),
        "poses": (n, 4, 4),
        "overlap_matrix": (n, n),
        "scale_ratio_matrix": (n, n),
    }
    for k, shape in shapes.items():
        if info[k].shape != shape:
            raise RordError(f"scene info {where}: {k} has shape {info[k].shape}, not {shape}")
        if k != "depth_paths" and info[k].dtype.kind not in "fiu":
            raise RordError(f"scene info {where}: {k} is {info[k].dtype}, not numbers")
    for k in ("image_paths", "depth_paths"):
        for i, s in enumerate(info[k]):
            s = s.decode("utf8", "replace") if isinstance(s, bytes) else str(s)
            pp = PurePosixPath(s.replace("\\", "/"))
            if s and (pp.is_absolute() or ".." in pp.parts):
                raise RordError(
                    f"scene info {where}: {k}[{i}] = {s!r} leaves the MegaDepth root "
                    "(paths must be relative, without '..')"
                )
    registered = np.array(
        [bool(str(a)) and bool(str(b)) for a, b in zip(info["image_paths"], info["depth_paths"])],
        bool,
    )
    for k in ("intrinsics", "poses"):
        bad = registered & ~np.all(np.isfinite(info[k]), axis=(1, 2))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise RordError(f"scene info {where}: {k}[{i}] of a registered image is not finite")


def read_scene_info(path: str | Path) -> dict[str, np.ndarray]:
    """The pickle-free scene info training reads (``np.load(allow_pickle=False)``: nothing runs)."""
    p = Path(path)
    if not p.is_file():
        raise RordError(f"scene info not found: {p}")
    try:
        with p.open("rb") as fh:
            is_zip = fh.read(4) == b"PK\x03\x04"
        if not is_zip:
            raise RordError(f"scene info {p} is not an .npz archive")
        z = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError, MemoryError, zipfile.BadZipFile) as e:
        raise RordError(f"cannot read scene info {p}: {_line(e)}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise RordError(f"scene info {p} is not an .npz archive")
    try:
        missing = [k for k in SCENE_KEYS if k not in z.files]
        if missing:
            raise RordError(f"scene info {p} lacks {', '.join(missing)}")
        info = {k: z[k] for k in SCENE_KEYS}
        version = int(z[FORMAT_KEY]) if FORMAT_KEY in z.files else FORMAT_VERSION
    except ValueError as e:
        if "allow_pickle" in str(e):
            raise RordError(
                f"scene info {p} holds pickled object arrays (D2-Net's original format); "
                + CONVERT_HINT
            ) from None
        raise RordError(f"cannot read scene info {p}: {_line(e)}") from None
    except (OSError, EOFError, TypeError, MemoryError, zipfile.BadZipFile) as e:
        raise RordError(f"cannot read scene info {p}: {_line(e)}") from None
    finally:
        z.close()
    if version != FORMAT_VERSION:
        raise RordError(f"scene info {p}: format version {version}, this rord reads 1")
    check_scene_info(info, str(p))
    info["image_paths"] = np.array([_text(s) for s in info["image_paths"]], dtype=str)
    info["depth_paths"] = np.array([_text(s) for s in info["depth_paths"]], dtype=str)
    for k in ("intrinsics", "poses", "overlap_matrix", "scale_ratio_matrix"):
        info[k] = info[k].astype(np.float64)
    return info


def _line(e: BaseException) -> str:
    """An exception as one line (crafted files can put newlines in names)."""
    return " ".join(str(e).split()) or type(e).__name__


def _text(s) -> str:
    return s.decode("utf8", "replace") if isinstance(s, bytes) else str(s)


def convert_scene_info(src: str | Path, dst: str | Path) -> list[Path]:
    """D2-Net scene info files (a folder of .npz, or one file) → pickle-free files in folder ``dst``.

    Reads object arrays with the restricted unpickler (see the module docstring); writes
    ``dst/<scene>.npz`` atomically. Refuses to write over its own input.
    """
    src, dst = Path(src), Path(dst)
    if src.is_dir():
        files = sorted(src.glob("*.npz"))
        if not files:
            raise RordError(f"{src}: no .npz scene info files")
    elif src.is_file():
        files = [src]
    else:
        raise RordError(f"scene info not found: {src}")
    if dst.exists() and not dst.is_dir():
        raise RordError(f"{dst} is a file, not a folder")
    targets = [dst / f.name for f in files]
    for f, t in zip(files, targets):
        if t.exists() and t.resolve() == f.resolve():
            raise RordError(f"{t} is the input itself: convert into another folder")
    for f in files:  # every file is checked before anything is written
        read_d2net_scene_info(f)
    dst.mkdir(parents=True, exist_ok=True)
    for f, t in zip(files, targets):
        write_scene_info(t, read_d2net_scene_info(f))
    return targets
