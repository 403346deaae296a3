"""Images: robust reading (any of grayscale, RGB, RGBA, palette, 8/16-bit, float → uint8 RGB),
atomic writing, and the image lists of many-image commands (a folder, a text list, or files).

Reading is guarded: the file's header is read first (Pillow reads only the header), and an image
of more than ``pixel_limit()`` pixels (default ``DEFAULT_MAX_PIXELS``; environment variable
``RORD_MAX_PIXELS`` to change it) is refused before any pixel is decoded, so a small compressed
file cannot claim gigabytes (a decompression bomb). Coordinates are in stored-pixel order: the
EXIF orientation tag is not applied (as COLMAP and the depth maps / calibrations of RGB-D data
use the stored pixel grid); ``image_header`` reports it.
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
import warnings
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, TiffImagePlugin, UnidentifiedImageError

from rord.conf import atomic_write_bytes
from rord.errors import RordError
from rord.io.text import read_lines

# every file suffix rord treats as an image (folders, lists, datasets)
IMAGE_EXTS = frozenset(
    {".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pnm", ".bmp", ".tif", ".tiff", ".webp"}
)

MIN_SIDE = (
    16  # smaller than this cannot hold a single 4-pixel feature cell with its 3x3 neighbourhood
)
# refuse images with more pixels than this before decoding them (200 MP: every camera sensor on
# sale; a 200 MP RGB image alone takes 600 MB decoded); RORD_MAX_PIXELS overrides it
DEFAULT_MAX_PIXELS = 200_000_000
MAX_PIXELS_ENV = "RORD_MAX_PIXELS"
EXIF_IFD = 0x8769  # the Exif sub-IFD (focal length tags)
EXIF_ORIENTATION = 0x0112
_PIL_LOCK = threading.Lock()


def pixel_limit() -> int:
    """The pixel limit of ``read_image``: ``RORD_MAX_PIXELS`` if set, else ``DEFAULT_MAX_PIXELS``."""
    raw = os.environ.get(MAX_PIXELS_ENV, "").strip().replace("_", "")
    if not raw:
        return DEFAULT_MAX_PIXELS
    try:
        value = int(float(raw)) if raw.lower() not in ("inf", "nan") else -1
    except ValueError:
        value = -1
    if value <= 0:
        raise RordError(f"{MAX_PIXELS_ENV} must be a positive number of pixels, got {raw!r}")
    return value


@dataclass(frozen=True)
class ImageHeader:
    """What an image file's header says, read without decoding its pixels."""

    width: int
    height: int
    format: str  # Pillow's name: PNG, JPEG, TIFF, WEBP, BMP, PPM ...
    orientation: int = 1  # EXIF orientation tag (1: none / upright; not applied by rord)
    camera: str = ""  # EXIF make, model and focal length ('' without EXIF): which camera shot it

    @property
    def pixels(self) -> int:
        return self.width * self.height


def image_header(path: str | Path) -> ImageHeader | None:
    """Size, format and EXIF orientation from the header (None: a format Pillow cannot parse)."""
    p = Path(path)
    with _PIL_LOCK, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Pillow warns about odd EXIF blocks
        limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None  # we apply our own limit
        try:
            with Image.open(p) as im:
                w, h = im.size
                fmt = im.format or "?"
                orientation, camera = _exif(im)
        except UnidentifiedImageError:
            return _tiff_header(p)
        except PermissionError:
            raise RordError(f"cannot read image (permission denied): {p}") from None
        except (OSError, SyntaxError, ValueError, EOFError) as e:
            raise RordError(
                f"cannot decode image (corrupt or truncated: {_first_line(e)}): {p}"
            ) from None
        finally:
            Image.MAX_IMAGE_PIXELS = limit
    return ImageHeader(int(w), int(h), fmt, orientation if 1 <= orientation <= 8 else 1, camera)


def _exif(im: Image.Image) -> tuple[int, str]:
    """The EXIF orientation tag and the camera (make, model, focal length), from header data
    only (a PNG's getexif() would decode it all)."""
    try:
        if im.format == "PNG":
            exif = Image.Exif()
            if "exif" in im.info:
                exif.load(im.info["exif"])
        else:
            exif = im.getexif()
        orientation = int(exif.get(EXIF_ORIENTATION, 1) or 1)
    except Exception:  # noqa: BLE001 - a broken EXIF block is no reason to refuse the image
        return 1, ""
    try:
        sub = exif.get_ifd(EXIF_IFD)
        parts = [exif.get(271), exif.get(272), sub.get(37386), sub.get(41989)]
        camera = "/".join("" if v is None else str(v).strip() for v in parts).strip("/")
    except Exception:  # noqa: BLE001 - no camera said: grouped by size alone
        camera = ""
    return orientation, camera


def _tiff_header(p: Path) -> ImageHeader | None:
    """Width and height of a TIFF's first image from its tags (TIFFs Pillow cannot open, e.g.
    32-bit float RGB, which OpenCV decodes)."""
    with open(p, "rb") as f:
        head = f.read(8)
        if head[:4] not in (b"II*\x00", b"MM\x00*"):
            return None
        try:
            ifd = TiffImagePlugin.ImageFileDirectory_v2(head)
            f.seek(ifd.next)
            ifd.load(f)
            w, h = int(ifd[256]), int(ifd[257])  # ImageWidth, ImageLength
        except Exception:  # noqa: BLE001 - unreadable tags: let the decoder judge the file
            return None
    return ImageHeader(w, h, "TIFF", int(ifd.get(EXIF_ORIENTATION, 1) or 1))


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def check_image_size(width: int, height: int, path: str | Path, limit: int | None = None) -> None:
    """One-line errors for an image too large (over the pixel limit) or too small."""
    limit = pixel_limit() if limit is None else int(limit)
    if width * height > limit:
        raise RordError(
            f"image too large: {path} is {width}×{height} ({width * height / 1e6:.1f} megapixels), "
            f"over the limit of {limit / 1e6:g} megapixels (set {MAX_PIXELS_ENV} to raise it)"
        )
    if min(width, height) < MIN_SIDE:
        raise RordError(
            f"image too small ({width}×{height}); each side must be at least {MIN_SIDE} px: {path}"
        )


def to_rgb_uint8(image: np.ndarray) -> np.ndarray:
    """Convert an array of any common layout / dtype to H×W×3 uint8 RGB."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise RordError(f"unsupported image shape {img.shape}: expected H×W, H×W×3 or H×W×4")
    if img.dtype == np.uint8:
        pass
    elif img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif np.issubdtype(img.dtype, np.floating):
        if not np.all(np.isfinite(img)):
            raise RordError("image contains NaN or infinite values")
        hi = 1.0 if img.max() <= 1.0 else 255.0
        img = np.clip(img / hi * 255.0, 0, 255).round().astype(np.uint8)
    elif img.dtype == np.bool_:
        img = img.astype(np.uint8) * 255
    elif np.issubdtype(img.dtype, np.integer):
        img = np.clip(img, 0, 255).astype(np.uint8)
    else:
        raise RordError(f"unsupported image dtype {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    h, w = img.shape[:2]
    if min(h, w) < MIN_SIDE:
        raise RordError(f"image too small ({w}×{h}); each side must be at least {MIN_SIDE} px")
    return np.ascontiguousarray(img)


def read_image(path: str | Path, max_pixels: int | None = None) -> np.ndarray:
    """Read an image file as H×W×3 uint8 RGB in stored-pixel order, with a one-line error for
    anything unreadable; images over ``max_pixels`` (default: ``pixel_limit()``) are refused from
    their header, before decoding."""
    p = Path(path)
    if not p.exists():
        raise RordError(f"image not found: {p}")
    if p.is_dir():
        raise RordError(f"expected an image file, got a directory: {p}")
    if not p.is_file():
        raise RordError(f"not a regular file: {p}")
    if p.stat().st_size == 0:
        raise RordError(f"image file is empty: {p}")
    limit = pixel_limit() if max_pixels is None else int(max_pixels)
    header = image_header(p)
    if header is not None:
        check_image_size(header.width, header.height, p, limit)
    try:
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as e:
        raise RordError(f"cannot read image {p}: {_first_line(e)}") from None
    if header is not None and header.format == "PNG":
        problem = png_problem(data)
        if problem:  # libpng would print its own complaint on stderr before failing
            raise RordError(f"cannot decode image (corrupt or truncated PNG: {problem}): {p}")
    img = _decode(data)
    if img is None:
        raise RordError(f"cannot decode image (not an image, truncated or unsupported format): {p}")
    check_image_size(img.shape[1], img.shape[0], p, limit)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    try:
        return to_rgb_uint8(img)
    except RordError as e:
        raise RordError(f"{p}: {e}") from None


def png_problem(data: np.ndarray | bytes) -> str | None:
    """Why a PNG's bytes are broken (a chunk cut short, a CRC mismatch, no IEND), or None.

    Walks the chunks with zlib's CRC (about 1 GB/s, a few % of decoding)."""
    mv = memoryview(data).cast("B")
    size, pos = len(mv), 8
    while pos + 12 <= size:
        n = int.from_bytes(mv[pos : pos + 4], "big")
        end = pos + 12 + n
        kind = bytes(mv[pos + 4 : pos + 8])
        if end > size:
            return f"file ends inside its {kind.decode('latin-1')} chunk"
        if zlib.crc32(mv[pos + 4 : pos + 8 + n]) != int.from_bytes(mv[pos + 8 + n : end], "big"):
            return f"CRC error in its {kind.decode('latin-1')} chunk"
        pos = end
        if kind == b"IEND":
            return None
    return "file ends before its IEND chunk"


def _decode(data: np.ndarray) -> np.ndarray | None:
    """cv2.imdecode without OpenCV's own log lines on stderr (the caller reports failures)."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error:
        return None
    finally:
        log.setLogLevel(level)


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB image atomically (temporary file, then rename)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    ext = p.suffix or ".png"
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RordError(f"cannot encode image as {ext}: {p}")
    atomic_write_bytes(p, buf.tobytes())


def is_image_file(p: Path) -> bool:
    return p.suffix.lower() in IMAGE_EXTS and p.is_file()


def natural_key(s: str) -> list:
    """Sort key that orders 'img2' before 'img10'."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(s))]


def list_images(
    images: str | Path | None, inputs: Sequence[str] | None = None
) -> tuple[Path, list[str]]:
    """(root, names): the images of a folder (recursive), of a text list, or given as files.

    Names are paths relative to ``root`` with '/' separators; they become the store's keys. A
    list's relative lines are read from the list's folder.
    """
    if images is not None and inputs:
        raise RordError("give images either as files or with --images, not both")
    if images is None:
        if not inputs:
            raise RordError("no images given (--images DIR|LIST or image files)")
        paths = [Path(p).absolute() for p in inputs]
        for p in paths:
            if not p.is_file():
                raise RordError(f"image not found: {p}")
        root = Path(os.path.commonpath([str(p.parent) for p in paths]))
    else:
        src = Path(images)
        if src.is_dir():
            root = src.absolute()
            paths = sorted(
                (
                    p
                    for p in root.rglob("*")
                    if is_image_file(p)
                    and not any(part.startswith(".") for part in p.relative_to(root).parts)
                ),
                key=lambda p: natural_key(p.relative_to(root).as_posix()),
            )
            if not paths:
                raise RordError(f"no images ({', '.join(sorted(IMAGE_EXTS))}) found in {src}")
        elif src.is_file():
            base = src.absolute().parent
            lines = [ln.strip() for ln in read_lines(src, "image list")]
            paths = [base / ln for ln in lines if ln and not ln.startswith("#")]
            if not paths:
                raise RordError(f"image list {src} is empty")
            missing = [p for p in paths if not p.is_file()]
            if missing:
                raise RordError(f"{len(missing)} image(s) of {src} not found, e.g. {missing[0]}")
            paths = [Path(os.path.normpath(p)) for p in paths]
            parents = [str(p.parent) for p in paths]
            root = (
                base
                if all(_is_under(p, base) for p in paths)
                else Path(os.path.commonpath(parents))
            )
        else:
            raise RordError(f"--images: no such folder or list file: {src}")
    names = [p.relative_to(root).as_posix() for p in paths]
    dup = _first_duplicate(names)
    if dup is not None:
        raise RordError(f"image '{dup}' is listed twice")
    return root, names


def _is_under(p: Path, base: Path) -> bool:
    try:
        p.relative_to(base)
        return True
    except ValueError:
        return False


def _first_duplicate(items: Iterable[str]) -> str | None:
    seen: set[str] = set()
    for x in items:
        if x in seen:
            return x
        seen.add(x)
    return None


def identical_files(root: Path, names: Sequence[str]) -> dict[str, str]:
    """Byte-identical copies among ``names``: copy → the first name (in order) with its bytes.

    Only files of equal size are hashed, so a collection of distinct photos costs one ``stat``
    each; an unreadable file is never anyone's copy (reading it is left to the decoder)."""
    by_size: dict[int, list[str]] = {}
    for n in names:
        try:
            by_size.setdefault((root / n).stat().st_size, []).append(n)
        except OSError:
            continue
    copies: dict[str, str] = {}
    for group in by_size.values():
        if len(group) < 2:
            continue
        first: dict[bytes, str] = {}
        for n in group:
            try:
                digest = hashlib.sha256((root / n).read_bytes()).digest()
            except OSError:
                continue
            if digest in first:
                copies[n] = first[digest]
            else:
                first[digest] = n
    return copies
