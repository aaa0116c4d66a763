"""Triton python-backend model: raw camera frames + goal -> velocities, with vanp's contract preprocessing.

Written by ``vanp-export triton`` as ``NAME_raw/1/model.py`` beside ``model.onnx`` (the policy graph
with its ``velocities`` output) and ``vanp_contract.py`` (a copy of vanp's ``export/contract.py``:
stdlib + numpy). Per request, exactly one of

- ``images``: BYTES (B, τP), encoded JPEG or PNG files, oldest first, or
- ``frames``: UINT8 (B, τP, h, w, c), c in 1/3/4, any h x w,

plus ``goal`` FP32 (B, 2) (distance m, bearing rad). Each frame is made RGB, centre-cropped to the
model's aspect and resized with the contract's antialiased bilinear filter (``crop_resize``), as
vanp-serve does; then the graph runs on onnxruntime, all requests of one ``execute`` call as one
batch. A bad request gets an error response naming the field (``images[0][3]: ...``); the others in
the batch are still answered. Needs numpy, onnxruntime and Pillow; no vanp install.
"""

import io
import json
import math
import os
import sys
import warnings

import numpy as np
import onnxruntime as ort
import triton_python_backend_utils as pb_utils
from PIL import Image, UnidentifiedImageError

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # the copied contract beside this file
import vanp_contract  # noqa: E402

ACCEPTED_FORMATS = ("JPEG", "PNG")


class RequestError(ValueError):
    """A request that cannot be answered; the message starts with the offending field."""


def _to_array(img):
    """A decoded PIL image -> uint8 (H, W), (H, W, 3) or (H, W, 4), as vanp-serve's service/decode.py does."""
    mode = img.mode
    if mode in ("L", "RGB", "RGBA"):
        return np.asarray(img)
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        arr = np.asarray(img, dtype=np.uint32 if mode == "I" else np.uint16).astype(np.uint32)
        return (arr >> 8).clip(0, 255).astype(np.uint8)  # 16-bit grey: keep the top 8 bits
    if mode == "LA":
        return np.asarray(img.convert("L"))
    if mode in ("P", "PA") and "transparency" in img.info:
        return np.asarray(img.convert("RGBA"))
    return np.asarray(img.convert("RGB"))


def decode_image(data, field, max_pixels):
    """One JPEG/PNG file -> uint8 array; RequestError naming ``field`` on anything else."""
    data = bytes(data)
    if not data:
        raise RequestError(f"{field}: empty image (0 bytes); expected a JPEG or PNG file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:
        raise RequestError(f"{field}: not a decodable image; expected a JPEG or PNG file") from None
    except Exception as exc:
        raise RequestError(f"{field}: image data is corrupt or too large ({exc})") from None
    with img:
        if img.format not in ACCEPTED_FORMATS:
            raise RequestError(f"{field}: image format {img.format} is not accepted; expected JPEG or PNG")
        w, h = img.size
        if w * h > max_pixels:  # from the header, before a pixel is decoded
            raise RequestError(f"{field}: image is {w}x{h} = {w * h} pixels, above the limit of {max_pixels}")
        try:
            img.load()
            return _to_array(img)
        except Exception as exc:
            raise RequestError(f"{field}: image data is corrupt or truncated ({exc})") from None


class TritonPythonModel:
    """One onnxruntime session per model instance; the contract comes from config.pbtxt's parameters."""

    def initialize(self, args):
        cfg = json.loads(args["model_config"])
        params = {k: v["string_value"] for k, v in cfg.get("parameters", {}).items()}
        self.contract = vanp_contract.Contract.from_metadata(params)
        self.max_pixels = int(params.get("max_pixels", "16000000"))
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(params.get("intra_op_threads", "1"))
        so.inter_op_num_threads = 1
        path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "model.onnx")
        self.session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        self.graph_inputs = {i.name for i in self.session.get_inputs()}
        self.outputs = [o["name"] for o in cfg["output"]]

    def _frames(self, request):
        """The request's frames in the contract's geometry: (B, τP, H, W, 3) uint8."""
        T, H, W, _ = self.contract.frames_shape
        images = pb_utils.get_input_tensor_by_name(request, "images")
        frames = pb_utils.get_input_tensor_by_name(request, "frames")
        if (images is None) == (frames is None):
            raise RequestError("images/frames: send exactly one of images (encoded JPEG/PNG) or frames (uint8)")
        raw = images.as_numpy() if images is not None else frames.as_numpy()
        field = "images" if images is not None else "frames"
        if raw.ndim < 2 or raw.shape[1] != T:
            raise RequestError(f"{field}: expected {T} frames per sample (oldest first), got shape {list(raw.shape)}")
        out = np.empty((raw.shape[0], T, H, W, 3), np.uint8)  # (B, τP, H, W, 3)
        for b in range(raw.shape[0]):
            for t in range(T):
                where = f"{field}[{b}][{t}]"
                if images is not None:
                    pixels = decode_image(raw[b, t], where, self.max_pixels)
                else:
                    pixels = raw[b, t]  # (h, w, c)
                    if pixels.shape[0] * pixels.shape[1] > self.max_pixels:
                        raise RequestError(f"{where}: {pixels.shape[1]}x{pixels.shape[0]} pixels, above the limit of {self.max_pixels}")
                try:
                    out[b, t] = vanp_contract.crop_resize(pixels, H, W)
                except vanp_contract.ContractError as exc:
                    raise RequestError(f"{where}: {exc}") from None
        return out

    def _goal(self, request, batch):
        goal = pb_utils.get_input_tensor_by_name(request, "goal").as_numpy().astype(np.float32)  # (B, 2)
        if goal.shape[0] != batch:
            raise RequestError(f"goal: batch {goal.shape[0]} differs from the frames' batch {batch}")
        limit = self.contract.goal.max_distance
        for b, (distance, bearing) in enumerate(goal):
            if not (math.isfinite(distance) and math.isfinite(bearing)):
                raise RequestError(f"goal[{b}]: distance and bearing must be finite")
            if not 0.0 <= distance <= limit:
                raise RequestError(f"goal[{b}]: distance must be in [0, {limit}] m, got {distance}")
        return goal

    def _velocity(self, request, batch):
        """(B, τP, 2) float32 odometry (v m/s, ω rad/s) for a model that takes it (contract io.velocity_name)."""
        name = self.contract.io.velocity_name
        tensor = pb_utils.get_input_tensor_by_name(request, name)
        T = self.contract.input.n_frames
        if tensor is None:
            raise RequestError(f"{name}: required by this model: (B, {T}, 2) odometry (v m/s, omega rad/s), oldest first")
        vel = tensor.as_numpy().astype(np.float32)
        if vel.shape != (batch, T, 2) or not np.isfinite(vel).all():
            raise RequestError(f"{name}: expected finite (B={batch}, {T}, 2), got shape {list(vel.shape)}")
        return vel

    def execute(self, requests):
        responses = [None] * len(requests)
        good, frames, goals, vels = [], [], [], []
        for i, request in enumerate(requests):
            try:
                f = self._frames(request)
                goals.append(self._goal(request, f.shape[0]))
                if self.contract.io.velocity_name is not None:
                    vels.append(self._velocity(request, f.shape[0]))
                frames.append(f)
                good.append(i)
            except RequestError as exc:
                responses[i] = pb_utils.InferenceResponse(
                    output_tensors=[], error=pb_utils.TritonError(str(exc), pb_utils.TritonError.INVALID_ARG)
                )
        if good:
            io_ = self.contract.io
            feeds = {io_.goal_name: np.concatenate(goals)}  # (sum of B, 2)
            if io_.frames_name in self.graph_inputs:  # a goal-only baseline graph has no frames input
                feeds[io_.frames_name] = np.concatenate(frames)  # (sum of B, τP, H, W, 3)
            if io_.velocity_name is not None:
                feeds[io_.velocity_name] = np.concatenate(vels)  # (sum of B, τP, 2)
            try:
                results = self.session.run(self.outputs, feeds)
            except Exception as exc:
                for i in good:
                    responses[i] = pb_utils.InferenceResponse(output_tensors=[], error=pb_utils.TritonError(f"onnxruntime: {exc}"))
                return responses
            start = 0
            for i, f in zip(good, frames, strict=True):
                size = f.shape[0]
                tensors = [
                    pb_utils.Tensor(name, np.ascontiguousarray(out[start : start + size], np.float32))
                    for name, out in zip(self.outputs, results, strict=True)
                ]
                responses[i] = pb_utils.InferenceResponse(output_tensors=tensors)
                start += size
        return responses
