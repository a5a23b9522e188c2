"""Information maps from pictures (PNG, JPEG, ...) or ``.npy`` arrays, for ``[density] type = "image"``.

Pictures are read with Pillow. The size is read from the file's header and checked against
``MAX_PIXELS`` before any pixel is decoded (a small file may claim a huge picture: a
"decompression bomb"). Brightness is the mean of the red, green and blue channels times the
alpha channel, so transparent pixels carry no information whatever their colour. ``.npy``
arrays are opened memory-mapped (no pickle) so that their size too is checked before loading.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .problem_schema import ProblemFileError, err
from ..core.files import StoreError, regular_file

# 4096 x 4096: the map becomes a piecewise-constant density whose Fourier coefficients are
# computed cell by cell; beyond this the picture, not the problem, would dominate memory and time.
MAX_PIXELS = 4096 * 4096
KEY = "density.file"


def _too_large(shape) -> None:
    pixels = int(np.prod(shape, dtype=np.float64))
    if pixels > MAX_PIXELS:
        size = " x ".join(str(int(s)) for s in shape)
        raise err(
            KEY,
            f"the map has {size} pixels ({pixels * 8 / 2**30:.3g} GiB as numbers); the limit is "
            f"{MAX_PIXELS} pixels (e.g. 4096 x 4096): scale the picture down",
        )


def _picture(path: Path, invert: bool) -> np.ndarray:
    from PIL import Image, ImageOps

    try:
        with Image.open(path) as opened:
            _too_large(opened.size)  # from the header, before decoding
            # a camera's EXIF orientation says how the picture is shown: the map is what is shown
            img = ImageOps.exif_transpose(opened)
            if img.mode in ("I", "I;16", "I;16B", "I;16L", "F"):  # high-depth grayscale, no alpha
                gray, alpha = np.asarray(img, dtype=float), 1.0
                gray = gray / max(float(gray.max()), 1e-300)
            else:
                rgba = np.asarray(img.convert("RGBA"), dtype=float) / 255.0
                gray, alpha = rgba[..., :3].mean(axis=-1), rgba[..., 3]
    except Image.DecompressionBombError as exc:  # Pillow refuses to even open pictures this large
        raise err(
            KEY,
            f"{path} claims a picture too large to decode ({str(exc).split(',')[0]}); the limit is "
            f"{MAX_PIXELS} pixels (e.g. 4096 x 4096): scale the picture down",
        ) from None
    if invert:
        gray = 1.0 - gray
    return np.flipud(gray * alpha).T  # row 0 is the top of the picture; values[i_x, i_y]


def _array(path: Path) -> np.ndarray:
    arr = np.load(path, mmap_mode="r", allow_pickle=False)
    _too_large(arr.shape)
    if arr.dtype.kind not in "iuf":  # complex: which part is the information? bool, text: not numbers
        raise err(KEY, f"{path} holds {arr.dtype} values; the map needs real numbers")
    return np.asarray(arr, dtype=float)


def gaussian_blur(values: np.ndarray, sigmas_px) -> np.ndarray:
    """Separable Gaussian blur with standard deviations ``sigmas_px`` (in cells) per axis."""
    out = values
    for axis, s in enumerate(sigmas_px):
        if s <= 0:
            continue
        r = int(np.ceil(4 * s))
        t = np.arange(-r, r + 1)
        kern = np.exp(-0.5 * (t / s) ** 2)
        kern /= kern.sum()
        pad = [(0, 0)] * out.ndim
        pad[axis] = (r, r)
        padded = np.pad(out, pad, mode="reflect")
        out = np.apply_along_axis(lambda line: np.convolve(line, kern, mode="valid"), axis, padded)
    return out


def unreadable(path: Path) -> str | None:
    """Why the map file ``path`` cannot be read, in one clause naming its resolved path (None when
    it is a regular file): a FIFO would block forever, a folder is no map."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return (
            f"cannot read {path.name}: there is no file {path.resolve()} (a relative path starts from the "
            "problem file's folder)"
        )
    try:
        regular_file(path.resolve())
    except StoreError as exc:
        return f"cannot read {path.name}: {exc}"
    return None


def load_image(path: Path, lengths, blur: float = 0.0, invert: bool = False) -> np.ndarray:
    """A map as GridDensity values[i_x, i_y]; brighter (and more opaque) = more information.

    ``invert``: dark = more information (for a picture: 1 - brightness, still times alpha;
    for an array: max - value). ``blur``: standard deviation of a Gaussian blur in domain units."""
    path = Path(path)
    if (problem := unreadable(path)) is not None:
        raise err(KEY, problem)
    try:
        values = _array(path) if path.suffix.lower() == ".npy" else _picture(path, invert)
    except ProblemFileError:
        raise
    except Exception as exc:  # unreadable or not an image
        raise err(KEY, f"cannot read {path} as an image or .npy array ({type(exc).__name__})") from None
    if values.ndim != len(lengths):
        raise err(KEY, f"the map has {values.ndim} dimensions but the domain has {len(lengths)}")
    if not np.all(np.isfinite(values)) or values.min() < 0:
        raise err(KEY, "the map must be finite and >= 0")
    if invert and path.suffix.lower() == ".npy":
        values = values.max() - values
    if blur > 0:
        values = gaussian_blur(values, [blur * n / L for n, L in zip(values.shape, lengths)])
    if values.sum() <= 0:
        raise err(KEY, "the map has no mass (all zero)")
    return values
