"""Request images: JPEG/PNG bytes -> the contract's (τP, H, W, 3) uint8 frames, or a clear InputError.

Decoding is defensive because the bytes come from the network: the declared size is checked
against a pixel limit *before* any pixel is decoded (decompression bombs), truncated files are
errors rather than grey padding, and only JPEG and PNG are accepted.

Colour and grey JPEGs (what cameras send) go through simplejpeg: libjpeg-turbo with Pillow's own
decoding settings (exact DCT, fancy upsampling), so the pixels are identical, at less than half of
Pillow's per-image cost on 98x126 frames (``bench/run.py http`` prints both). Anything simplejpeg
refuses or warns about (CMYK, corrupt or truncated data) takes Pillow's path, which decides.

Geometry (centre-crop, antialiased bilinear resize, RGB conversion) is the contract's own
``crop_resize``, the same function the dataset writer uses, so a served frame matches a training
frame bit for bit.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence

import numpy as np
from PIL import Image, UnidentifiedImageError

try:  # optional: the serve extra installs it; without it every image takes the Pillow path
    import simplejpeg
except ImportError:  # pragma: no cover - exercised only on installs without the wheel
    simplejpeg = None

from export.contract import Contract, ContractError, crop_resize

#: Formats accepted on the wire (PIL format names).
ACCEPTED_FORMATS = ("JPEG", "PNG")
DEFAULT_MAX_PIXELS = 16_000_000
_JPEG_MAGIC = b"\xff\xd8\xff"
#: JPEG colour spaces simplejpeg decodes exactly as Pillow does (others, e.g. CMYK/YCCK, take Pillow's path).
_FAST_JPEG_SPACES = {"YCbCr": "RGB", "RGB": "RGB", "Gray": "GRAY"}


class InputError(ValueError):
    """Bad client input: ``field`` names the offending part of the request, ``message`` says what was expected."""

    def __init__(self, field: str, message: str, status: int = 422) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message
        self.status = status  # HTTP status: 422 for a wrong request, 400 for a body that is not even parseable

    def to_body(self) -> dict[str, str]:
        """The JSON error body HTTP (422/400) and Zenoh error replies carry."""
        return {"detail": f"{self.field}: {self.message}", "field": self.field}


def _to_array(img: Image.Image) -> np.ndarray:
    """A decoded PIL image -> uint8 (H, W), (H, W, 3) or (H, W, 4) for ``crop_resize`` (which makes RGB)."""
    mode = img.mode
    if mode in ("L", "RGB", "RGBA"):
        return np.asarray(img)
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        # 16-bit grayscale PNG: keep the top 8 bits (PIL's convert("L") would clip instead of scale).
        arr = np.asarray(img, dtype=np.uint32 if mode == "I" else np.uint16).astype(np.uint32)
        return (arr >> 8).clip(0, 255).astype(np.uint8)
    if mode == "LA":
        return np.asarray(img.convert("L"))
    if mode in ("P", "PA") and "transparency" in img.info:
        return np.asarray(img.convert("RGBA"))
    return np.asarray(img.convert("RGB"))  # P, CMYK (JPEG), YCbCr, 1 ...


def _too_many_pixels(field: str, w: int, h: int, max_pixels: int) -> InputError:
    return InputError(field, f"image is {w}x{h} = {w * h} pixels, above the limit of {max_pixels} (decompression bomb?)")


def _decode_jpeg_fast(data: bytes, *, field: str, max_pixels: int) -> np.ndarray | None:
    """A JPEG -> uint8 (H, W, 3) or (H, W) via simplejpeg, or None when Pillow should decide instead."""
    if simplejpeg is None or data[:3] != _JPEG_MAGIC:
        return None
    try:
        h, w, space, _subsampling = simplejpeg.decode_jpeg_header(data)
    except ValueError:
        return None  # a header libjpeg cannot read: Pillow's error message names the problem
    target = _FAST_JPEG_SPACES.get(space)
    if target is None:
        return None
    if w < 1 or h < 1:
        return None
    if w * h > max_pixels:  # from the header, before a single pixel is decoded
        raise _too_many_pixels(field, w, h, max_pixels)
    try:
        # strict: libjpeg's warnings (truncated or corrupt data) raise instead of padding with grey.
        arr = simplejpeg.decode_jpeg(data, colorspace=target, fastdct=False, fastupsample=False, strict=True)
    except ValueError:
        return None
    return arr[..., 0] if target == "GRAY" else arr  # (H, W, 1) -> (H, W)


def decode_image(data: bytes, height: int, width: int, *, field: str, max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """One JPEG/PNG -> (height, width, 3) uint8 via the contract's crop/resize; raises InputError naming ``field``."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise InputError(field, f"expected image bytes, got {type(data).__name__}")
    if len(data) == 0:
        raise InputError(field, "empty image (0 bytes); expected a JPEG or PNG file")
    data = bytes(data)
    fast = _decode_jpeg_fast(data, field=field, max_pixels=max_pixels)
    if fast is not None:
        try:
            return crop_resize(fast, height, width)
        except ContractError as exc:
            raise InputError(field, str(exc)) from None
    try:
        with warnings.catch_warnings():
            # PIL warns (and above 2x errors) on huge images; our own limit below is the policy.
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except (UnidentifiedImageError, Image.DecompressionBombWarning, Image.DecompressionBombError) as exc:
        if isinstance(exc, UnidentifiedImageError):
            raise InputError(field, "not a decodable image; expected a JPEG or PNG file") from None
        raise InputError(field, f"image is above the limit of {max_pixels} pixels (decompression bomb?): {exc}") from None
    except Exception as exc:  # any parser failure on hostile bytes is the client's problem, not a 500
        raise InputError(field, f"image data is corrupt or truncated ({exc}); expected a JPEG or PNG file") from None
    with img:
        if img.format not in ACCEPTED_FORMATS:
            raise InputError(field, f"image format {img.format} is not accepted; expected JPEG or PNG")
        w, h = img.size
        if w < 1 or h < 1:
            raise InputError(field, f"image has no pixels ({w}x{h})")
        if w * h > max_pixels:
            raise _too_many_pixels(field, w, h, max_pixels)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", Image.DecompressionBombWarning)
                img.load()  # raises on truncated data (LOAD_TRUNCATED_IMAGES stays False)
            arr = _to_array(img)
        except Exception as exc:
            raise InputError(field, f"image data is corrupt or truncated ({exc})") from None
    try:
        return crop_resize(arr, height, width)
    except ContractError as exc:
        raise InputError(field, str(exc)) from None


def decode_frames(
    images: Sequence[bytes], contract: Contract, field: str = "frames", *, max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """Exactly τP JPEG/PNG images, oldest first -> (τP, H, W, 3) uint8 in the contract's geometry."""
    spec = contract.input
    if not isinstance(images, Sequence) or isinstance(images, bytes | str):
        raise InputError(field, f"expected a list of {spec.n_frames} images, oldest first")
    if len(images) != spec.n_frames:
        raise InputError(field, f"expected exactly {spec.n_frames} frames (oldest first), got {len(images)}")
    out = np.empty((spec.n_frames, spec.height, spec.width, 3), np.uint8)  # (τP, H, W, 3)
    for i, data in enumerate(images):
        out[i] = decode_image(data, spec.height, spec.width, field=f"{field}[{i}]", max_pixels=max_pixels)
    return out
