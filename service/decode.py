"""The decode stage: request bytes (a ``/predict`` JSON body, multipart parts, camera messages) -> typed inputs.

:func:`parse_predict_json` turns a JSON body (bytes, text or a parsed dict) into
:class:`~service.schemas.PredictInputs`; :func:`inputs_from_parts` does the same for already separated
parts (multipart); HTTP and Zenoh refuse the same inputs with the same :class:`InputError` naming the
field. Range checks that depend on the model (frame count, goal distance limit) take the contract;
size limits come from :class:`service.settings.Settings`.

Image decoding is defensive because the bytes come from the network: the declared size is checked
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

import base64
import binascii
import io
import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

try:  # optional: the serve extra installs it; without it every image takes the Pillow path
    import simplejpeg
except ImportError:  # pragma: no cover - exercised only on installs without the wheel
    simplejpeg = None

from pydantic import ValidationError

from export.contract import Contract, ContractError, crop_resize
from service.errors import InputError
from service.schemas import PredictInputs, PredictRequest
from service.settings import Settings

#: Formats accepted on the wire (PIL format names).
ACCEPTED_FORMATS = ("JPEG", "PNG")
#: The defaults of the service's limits (Settings holds the numbers; these are only read from it).
DEFAULT_MAX_PIXELS: int = Settings.model_fields["max_image_pixels"].default
DEFAULT_MAX_IMAGE_BYTES: int = Settings.model_fields["max_image_bytes"].default
#: Bearing tolerance beyond ±π (float rounding of atan2 results).
BEARING_EPS = 1e-6
_JPEG_MAGIC = b"\xff\xd8\xff"
#: JPEG colour spaces simplejpeg decodes exactly as Pillow does (others, e.g. CMYK/YCCK, take Pillow's path).
_FAST_JPEG_SPACES = {"YCbCr": "RGB", "RGB": "RGB", "Gray": "GRAY"}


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


# --------------------------------------------------------------------------------------------
# The /predict body: JSON (or multipart parts) -> PredictInputs
# --------------------------------------------------------------------------------------------


def _field_of(loc: tuple[int | str, ...]) -> str:
    """Pydantic error location -> ``frames[2]`` / ``goal.distance`` style field name."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "body"


def input_error_from_validation(exc: ValidationError) -> InputError:
    """First pydantic error -> InputError (field + human message)."""
    err = exc.errors(include_url=False)[0]
    field = _field_of(tuple(err.get("loc", ())))
    msg = err.get("msg", "invalid value")
    if err.get("type") == "missing":
        msg = "required field is missing"
    elif err.get("type") == "extra_forbidden":
        msg = "unknown field (expected frames, goal, request_id)"
    elif err.get("type") == "json_invalid":
        return InputError("body", f"not valid JSON ({err.get('ctx', {}).get('error', msg)})", status=400)
    elif err.get("type") == "model_type":
        msg = "expected a JSON object"
    return InputError(field, msg)


def validate_goal(distance: Any, bearing: Any, contract: Contract, field: str = "goal") -> np.ndarray:
    """Finite, in-range polar goal -> (2,) float32; raises InputError naming ``goal.distance``/``goal.bearing``."""
    values = {}
    for name, value in (("distance", distance), ("bearing", bearing)):
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise InputError(f"{field}.{name}", f"expected a number, got {type(value).__name__}")
        try:
            v = float(value)
        except ValueError:
            raise InputError(f"{field}.{name}", f"expected a number, got {value!r}") from None
        if not math.isfinite(v):
            raise InputError(f"{field}.{name}", f"must be finite, got {value!r}")
        values[name] = v
    max_d = contract.goal.max_distance
    if not 0.0 <= values["distance"] <= max_d:
        raise InputError(f"{field}.distance", f"must be in [0, {max_d}] m, got {values['distance']}")
    if abs(values["bearing"]) > math.pi + BEARING_EPS:
        raise InputError(f"{field}.bearing", f"must be in [-pi, pi] rad, got {values['bearing']}")
    return np.asarray([values["distance"], values["bearing"]], np.float32)


#: Largest |v| (m/s) or |ω| (rad/s) a velocity input may carry: far beyond any ground robot, so only garbage is refused.
MAX_VELOCITY = 100.0


def validate_velocity(value: Any, contract: Contract, field: str = "velocity") -> np.ndarray | None:
    """The robot's odometry velocity for a model that takes it -> (τP, 2) float32; None for one that does not (a
    velocity sent to it anyway is ignored). InputError names ``velocity`` (or ``velocity[i]``) and the expectation."""
    if not contract.takes_velocity:
        return None
    n = contract.input.n_frames
    expect = f"{n} [v m/s, ω rad/s] pairs, oldest first: the odometry over each frame's period"
    if value is None:
        raise InputError(field, f"this model takes the robot's velocity: {expect}")
    if not isinstance(value, list | tuple) or len(value) != n:
        got = f"{len(value)} entries" if isinstance(value, list | tuple) else type(value).__name__
        raise InputError(field, f"expected {expect}, got {got}")
    out = np.empty((n, 2), np.float32)
    for i, pair in enumerate(value):
        if not isinstance(pair, list | tuple) or len(pair) != 2:
            raise InputError(f"{field}[{i}]", "expected a [v m/s, ω rad/s] pair")
        for j, x in enumerate(pair):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or abs(x) > MAX_VELOCITY:
                raise InputError(f"{field}[{i}]", f"expected finite numbers within ±{MAX_VELOCITY:g}, got {pair!r}")
            out[i, j] = x
    return out


def decode_base64(text: str, field: str, max_bytes: int) -> bytes:
    """Standard base64 (optionally a ``data:image/...;base64,`` URL) -> bytes, with a size limit."""
    if text.startswith("data:"):
        head, sep, text = text.partition(",")
        if not sep or not head.endswith(";base64"):
            raise InputError(field, "data URL must be of the form data:image/jpeg;base64,<data>")
    # Encoded length bounds the decoded length: refuse before allocating.
    if len(text) * 3 // 4 > max_bytes + 3:
        raise InputError(field, f"image is larger than the limit of {max_bytes} bytes")
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise InputError(field, "not valid base64 (standard alphabet, padded)") from None


def inputs_from_parts(
    images: Sequence[bytes], distance: Any, bearing: Any, request_id: str | None, contract: Contract, *,
    max_pixels: int = DEFAULT_MAX_PIXELS, velocity: Any = None,
) -> PredictInputs:
    """Already separated parts (multipart files and fields) -> PredictInputs; InputError names the field."""
    goal = validate_goal(distance, bearing, contract)
    vel = validate_velocity(velocity, contract)
    frames = decode_frames(images, contract, max_pixels=max_pixels)
    return PredictInputs(frames=frames, goal=goal, request_id=request_id, velocity=vel)


def parse_predict_json(
    body: bytes | str | dict[str, Any],
    contract: Contract,
    *,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    max_image_bytes: int = DEFAULT_MAX_IMAGE_BYTES,
) -> PredictInputs:
    """The ``/predict`` JSON body (bytes, text or parsed dict) -> PredictInputs, or InputError naming the field."""
    try:
        if isinstance(body, dict):
            request = PredictRequest.model_validate(body)
        else:
            if isinstance(body, bytes | bytearray) and len(body) == 0:
                raise InputError("body", "empty body; expected a JSON object with frames and goal", status=400)
            request = PredictRequest.model_validate_json(body)
    except ValidationError as exc:
        raise input_error_from_validation(exc) from None
    n = contract.input.n_frames
    if len(request.frames) != n:
        raise InputError("frames", f"expected exactly {n} frames (oldest first), got {len(request.frames)}")
    goal = validate_goal(request.goal.distance, request.goal.bearing, contract)
    vel = validate_velocity(request.velocity, contract)
    raw = [decode_base64(s, f"frames[{i}]", max_image_bytes) for i, s in enumerate(request.frames)]
    frames = decode_frames(raw, contract, max_pixels=max_pixels)
    return PredictInputs(frames=frames, goal=goal, request_id=request.request_id, velocity=vel)
