"""The camera without torch: intrinsics at another image size, the BEV flip's geometry,
undistortion, image decoding at the model's input size, and calibration files.

The training loader, ``aquabev predict`` and the ONNX predictor (which runs where torch is not
installed) all prepare an image here, so a deployed model sees exactly what training saw.

Conventions (one for the loader, the visible mask and every projection):

- Pixel centres are integers, as in OpenCV, ROS ``CameraInfo`` and the simulator: pixel k is
  centred at u = k and covers [k - 0.5, k + 0.5), so the image spans ``[-0.5, W - 0.5]``
  (``uscenes_tools.masks.camera_visible_mask`` uses the same extent). Resizing an image by
  ``s`` (``cv2.resize`` aligns pixel centres) maps u to ``s (u + 0.5) - 0.5``: ``fx -> s fx``,
  ``cx -> s (cx + 0.5) - 0.5``. ``F.grid_sample(align_corners=False)`` addresses the extent by
  ``x_n = 2 (u + 0.5) / W - 1``. Mirroring maps column k to ``W - 1 - k``.
- No distortion past the loader: the loader undistorts every image to its own K (one remap
  per camera, ``undistort_maps``), so the pinhole ``u = fx x / z + cx`` is exact for the image
  the model gets, and it is the pinhole the visible mask was computed with.
- The optical frame is OpenCV's (x right, y down, z forward); the reference frame REP-103
  (x forward, y left, z up, origin at the sonar).

This module imports numpy and OpenCV, never torch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from uscenes_tools.errors import FormatError


def rescale_intrinsics(K: np.ndarray, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> np.ndarray:
    """K of an image of size ``from_wh`` -> K of the same image resized to ``to_wh`` (W, H).

    Integer pixel centres: ``u' + 0.5 = s (u + 0.5)``, so the principal point moves by
    ``(s - 1) / 2`` besides scaling (a skew scales with ``sx``).
    """
    sx, sy = to_wh[0] / from_wh[0], to_wh[1] / from_wh[1]
    K2 = np.diag([sx, sy, 1.0]) @ np.asarray(K, dtype=np.float64)
    K2[0, 2] += 0.5 * (sx - 1.0)
    K2[1, 2] += 0.5 * (sy - 1.0)
    return K2


# Mirrors of the flip: u -> W - 1 - u in the image is x -> -x in the optical frame; y -> -y in the BEV.
_FLIP_CAMERA = np.diag([-1.0, 1.0, 1.0, 1.0])
_FLIP_BEV = np.diag([1.0, -1.0, 1.0, 1.0])


def flip_geometry(K: np.ndarray, T_ref_camera: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """The geometry of the BEV flip (image mirrored along u, BEV along y).

    A point p of the flipped world is ``F_bev p`` of the original; its pixel in the mirrored
    image is ``W - 1 - u`` (integer pixel centres: column k becomes column W - 1 - k). With
    ``c = T_camera_ref F_bev p'`` the original camera coordinates,
    ``W - 1 - u = fx (-c_x) / c_z + (W - 1 - cx)``: the flipped camera is ``F_cam c`` with
    ``cx' = W - 1 - cx``. So ``T'_ref_camera = F_bev T_ref_camera F_cam`` (still a rotation:
    two reflections) and ``K'`` is K with ``cx -> W - 1 - cx`` (a skew would change sign too).
    """
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, 2] = width - 1.0 - K2[0, 2]
    K2[0, 1] = -K2[0, 1]
    return K2, _FLIP_BEV @ np.asarray(T_ref_camera, dtype=np.float64) @ _FLIP_CAMERA


def undistort_maps(K: np.ndarray, D: np.ndarray, model: str, size_wh: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray] | None:
    """``cv2.remap`` maps that undistort an image of ``size_wh`` to the pinhole of its own K;
    None when the camera has no distortion (the remap would be the identity).

    ``model``: "plumb_bob" / "rational_polynomial" (OpenCV's radial-tangential model, zero
    padded coefficients are neutral), "equidistant" (fisheye, first four coefficients), or ""
    (none).
    """
    D = np.asarray(D, dtype=np.float64)
    if not model or not np.any(D):
        return None
    K = np.asarray(K, dtype=np.float64)
    if model == "equidistant":
        return cv2.fisheye.initUndistortRectifyMap(K, D[:4], np.eye(3), K, size_wh, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(K, D, np.eye(3), K, size_wh, cv2.CV_32FC1)


# Optical frame (x right, y down, z forward) in the REP-103 reference frame (x fwd, y left, z up).
R_REF_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def pinhole_camera(image_size: tuple[int, int], hfov_deg: float = 80.0, pitch_deg: float = 14.0,
                   position: tuple[float, float, float] = (-0.1, 0.0, 0.3)) -> tuple[np.ndarray, np.ndarray]:
    """(K, T_ref_camera) of a forward camera pitched down by ``pitch_deg`` at ``position`` in
    the BEV frame, principal point at the image centre ((W - 1) / 2 with integer pixel
    centres): the demo rig's kind of camera (above
    and a little behind the sonar), for synthetic batches (benchmarks, GPU check, tests)."""
    h, w = image_size
    f = 0.5 * w / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    p = np.radians(pitch_deg)  # about the reference y axis; positive looks down
    R_pitch = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])
    T = np.eye(4)
    T[:3, :3] = R_pitch @ R_REF_OPTICAL
    T[:3, 3] = position
    return K, T


_REDUCED_FLAGS = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                  (2, cv2.IMREAD_REDUCED_COLOR_2))


@dataclass(frozen=True)
class Lens:
    """A camera's intrinsics at its stored image size and its distortion (what undistorts)."""

    K: np.ndarray  # (3, 3) at the stored image's pixel size
    D: np.ndarray
    model: str  # "" when the camera has no distortion


class Undistorter:
    """``cv2.remap`` maps per (camera, decoded size), built once: undistorting is one remap."""

    def __init__(self) -> None:
        self._maps: dict[tuple, tuple[np.ndarray, np.ndarray] | None] = {}

    def __call__(self, rgb: np.ndarray, lens: Lens, stored_wh: tuple[int, int]) -> np.ndarray:
        size_wh = (rgb.shape[1], rgb.shape[0])
        key = (lens.K.tobytes(), lens.D.tobytes(), lens.model, size_wh)
        if key not in self._maps:
            self._maps[key] = undistort_maps(rescale_intrinsics(lens.K, stored_wh, size_wh), lens.D,
                                             lens.model, size_wh)
        maps = self._maps[key]
        if maps is None:
            return rgb
        return cv2.remap(rgb, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def decode_resized(data: bytes, encoding: str, width: int, height: int, size: tuple[int, int],
                   lens: Lens | None = None, undistorter: Undistorter | None = None) -> np.ndarray:
    """Image bytes -> ``(H, W, 3)`` uint8 RGB at ``size = (H, W)``.

    JPEG (and PNG) are decoded at the largest power-of-two reduction that still covers the
    output size (libjpeg's DCT scaling makes that several times cheaper than a full decode),
    undistorted when ``lens`` has distortion (to its own K, at the decoded size), then
    area-resized. Aspect ratio is not preserved: the model learns from what it is given.
    """
    out_h, out_w = size
    if encoding in ("jpeg", "png"):
        flag = next((f for k, f in _REDUCED_FLAGS if width >= k * out_w and height >= k * out_h),
                    cv2.IMREAD_COLOR)
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if bgr is None:
            raise FormatError(f"{encoding} image of {len(data)} bytes does not decode")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    else:
        # Imported here, not at the top: the GPU check imports this module without zarr.
        from uscenes_tools.store import decode_image

        rgb = decode_image(data, encoding, width, height)
    if lens is not None and lens.model:
        rgb = (undistorter or Undistorter())(rgb, lens, (width, height))
    if rgb.shape[:2] != (out_h, out_w):
        rgb = cv2.resize(rgb, (out_w, out_h), interpolation=cv2.INTER_AREA)
    return rgb


IMAGE_ENCODINGS = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}


@dataclass(frozen=True)
class Calibration:
    """A camera for prediction: lens at ``width`` x ``height`` and its pose in the BEV frame."""

    lens: Lens
    width: int
    height: int
    T_ref_camera: np.ndarray  # (4, 4)

    def intrinsics_at(self, image_size: tuple[int, int]) -> np.ndarray:
        """K at the model's input size (H, W)."""
        return rescale_intrinsics(self.lens.K, (self.width, self.height), (image_size[1], image_size[0]))


def _matrix(value, shape: tuple[int, ...], key: str, path: Path) -> np.ndarray:
    data = value.get("data") if isinstance(value, dict) else value
    try:
        out = np.asarray(data, dtype=np.float64).reshape(shape)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{path}: {key} is not a {'x'.join(map(str, shape))} matrix of numbers") from exc
    if not np.isfinite(out).all():
        raise FormatError(f"{path}: {key} is not finite")
    return out


def read_calibration(path: Path) -> Calibration:
    """A CameraInfo-style YAML / JSON calibration file plus ``T_ref_camera`` (module docstring)."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc})") from exc
    if Path(path).suffix.lower() == ".json":
        data = json.loads(text)
    else:
        from ruamel.yaml import YAML

        data = YAML(typ="safe").load(text)
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a mapping of calibration keys")
    missing = [k for k in ("T_ref_camera",) if k not in data]
    if missing or not any(k in data for k in ("camera_matrix", "K")):
        raise FormatError(f"{path}: a calibration needs camera_matrix (or K), image_width / image_height "
                          "(or width / height) and T_ref_camera (4 x 4, camera optical frame -> BEV frame)")
    K = _matrix(data.get("camera_matrix", data.get("K")), (3, 3), "camera_matrix", path)
    D = np.asarray((data.get("distortion_coefficients") or {}).get("data", [])
                   if isinstance(data.get("distortion_coefficients"), dict) else data.get("D", []), np.float64)
    width, height = data.get("image_width", data.get("width")), data.get("image_height", data.get("height"))
    if not isinstance(width, int) or not isinstance(height, int) or width <= 0 or height <= 0:
        raise FormatError(f"{path}: image_width and image_height must be positive integers")
    model = str(data.get("distortion_model", "plumb_bob")) if np.any(D) else ""
    return Calibration(Lens(K, D, model), width, height, _matrix(data["T_ref_camera"], (4, 4), "T_ref_camera", path))


def shard_calibration(session_dir: Path, row: int) -> Calibration:
    """The camera of frame ``row`` of a built session (``uscenes_tools.store.FrameCamera``)."""
    from uscenes_tools.store import TargetsReader

    camera = TargetsReader(session_dir).camera(row)
    return Calibration(Lens(camera.K, camera.D, camera.distortion_model), camera.width, camera.height,
                       camera.T_ref_camera)


def load_image(path: Path, size: tuple[int, int], calibration: Calibration | None = None,
               undistorter: Undistorter | None = None) -> np.ndarray:
    """An image file -> ``(H, W, 3)`` uint8 RGB at the model's input size (undistorted with the
    calibration's lens when one is given)."""
    encoding = IMAGE_ENCODINGS.get(path.suffix.lower())
    if encoding is None:
        raise FormatError(f"{path}: unsupported image type; expected {', '.join(sorted(IMAGE_ENCODINGS))}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FormatError(f"{path}: cannot be read ({exc})") from exc
    try:
        if calibration is None:
            return decode_resized(data, encoding, 0, 0, size)
        return decode_resized(data, encoding, calibration.width, calibration.height, size, calibration.lens,
                              undistorter)
    except FormatError as exc:
        raise FormatError(f"{path}: {exc}") from exc


