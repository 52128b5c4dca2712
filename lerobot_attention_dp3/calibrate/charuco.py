"""ChArUco board: the printable sheet, detection, intrinsics calibration and the pose of one view.

Board frame (OpenCV's ``CharucoBoard`` convention), metres: the origin is the outer corner of the board's
first square, the board's top-left corner on the printed sheet (caption below, axes drawn in the margin);
x runs along the first row of squares (to the right on the sheet), y down the first column, and
z = x cross y points into the board, away from someone looking at the printed side. The board is the
plane z = 0.

Pixel coordinates follow OpenCV: (u, v) with u to the right, v down, and the centre of the top-left
pixel at (0, 0).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from lerobot_attention_dp3.calibrate.geometry import project, rigid
from lerobot_attention_dp3.perception.calibration import CalibrationError, CameraIntrinsics, read_json

# A view needs this many ChArUco corners to take part in a calibration or a pose (a homography needs 4;
# 6 non-collinear corners keep a single view from being degenerate).
MIN_CORNERS = 6
# Fewer usable views than this cannot separate focal length, principal point and distortion.
MIN_INTRINSICS_VIEWS = 5
# Below this many views a calibration runs but is warned about.
RECOMMENDED_INTRINSICS_VIEWS = 10
# RMS reprojection error above which a calibration or pose is warned about (pixels). A good ChArUco
# calibration of a 640x480 colour stream reaches 0.2-0.5 px.
MAX_GOOD_RMS_PX = 1.0
# Relative one-sigma uncertainty of fx above which an intrinsics calibration is warned about.
MAX_GOOD_FOCAL_STD = 0.01
# Views must tilt the board (angle between its normal and the optical axis) for the focal length to be
# observable: none tilted this much is an error, fewer than MIN_TILTED_VIEWS a warning.
MIN_TILT_DEG = 15.0
MIN_TILTED_VIEWS = 3
# The image is cut into a COVERAGE_GRID x COVERAGE_GRID grid; a calibration whose corners reach fewer than
# MIN_COVERAGE of its cells is warned about (distortion is only constrained where corners were seen).
COVERAGE_GRID = 8
MIN_COVERAGE = 0.75

_MM_PER_INCH = 25.4
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-3)


class BoardNotFound(CalibrationError):
    """The ChArUco board was not found (or too little of it) in an image."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board's geometry.

    Attributes:
        squares_x: squares along the board's x axis (columns).
        squares_y: squares along its y axis (rows).
        square_m: side of one chessboard square, metres, as measured on the printed board.
        marker_m: side of one ArUco marker, metres (smaller than ``square_m``).
        dictionary: OpenCV predefined ArUco dictionary name, e.g. ``DICT_5X5_100``.
    """

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CalibrationError(
                f"Board: {self.squares_x}x{self.squares_y} squares is too small. Use at least 3x3 squares."
            )
        if not (0 < self.marker_m < self.square_m):
            raise CalibrationError(
                f"Board: marker {self.marker_m} m must be positive and smaller than the square "
                f"{self.square_m} m. Pass sizes in metres, e.g. --square-m 0.03 --marker-m 0.022."
            )
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise CalibrationError(
                f"Board: unknown ArUco dictionary {self.dictionary!r}. Use an OpenCV name such as "
                "DICT_5X5_100."
            )
        markers = (self.squares_x * self.squares_y) // 2
        available = self._dictionary().bytesList.shape[0]
        if markers > available:
            raise CalibrationError(
                f"Board: {self.squares_x}x{self.squares_y} squares need {markers} markers but "
                f"{self.dictionary} has {available}. Choose a larger dictionary (e.g. DICT_5X5_250)."
            )

    def _dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object (its corners in the board frame, metres)."""
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, self._dictionary()
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "squares_x": self.squares_x,
            "squares_y": self.squares_y,
            "square_m": self.square_m,
            "marker_m": self.marker_m,
            "dictionary": self.dictionary,
        }

    @classmethod
    def from_dict(cls, d: Any, source: str = "input") -> BoardSpec:
        keys = ("squares_x", "squares_y", "square_m", "marker_m", "dictionary")
        if not isinstance(d, dict) or any(k not in d for k in keys):
            raise CalibrationError(
                f"Board file {source}: expected an object with {', '.join(keys)}. Write it with "
                "`attention-dp3-calibrate board`."
            )
        try:
            return cls(
                squares_x=int(d["squares_x"]),
                squares_y=int(d["squares_y"]),
                square_m=float(d["square_m"]),
                marker_m=float(d["marker_m"]),
                dictionary=str(d["dictionary"]),
            )
        except (TypeError, ValueError) as e:
            raise CalibrationError(
                f"Board file {source}: {e}. Fix the numbers or regenerate the board."
            ) from e

    @classmethod
    def load(cls, path: str | Path) -> BoardSpec:
        data = read_json(
            path,
            "Board file",
            "Pass the JSON written next to the board PNG by `attention-dp3-calibrate board`.",
        )
        return cls.from_dict(data, source=str(path))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def render_board_sheet(spec: BoardSpec, px_per_square: int) -> np.ndarray:
    """Draw the printable sheet: the board inside a white margin holding its axes and a caption.

    Args:
        spec: the board.
        px_per_square: pixels per chessboard square (the board is drawn with whole-pixel squares).

    Returns:
        (H, W) uint8 grey image, W = (squares_x + 1) * px_per_square and H = (squares_y + 1) * px_per_square:
        the board's first square starts at pixel (m, m) with m = px_per_square // 2.
    """
    if px_per_square < 20:
        raise CalibrationError(
            f"Board sheet: {px_per_square} px per square is too coarse to print. Raise --dpi."
        )
    m = px_per_square // 2
    width, height = spec.squares_x * px_per_square, spec.squares_y * px_per_square
    sheet = np.full((height + 2 * m, width + 2 * m), 255, np.uint8)
    board_img = spec.board().generateImage((width, height), marginSize=0, borderBits=1)
    sheet[m : m + height, m : m + width] = board_img

    # The board's x and y axes along its top and left edges, in the margin so detection is undisturbed.
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, max(1, px_per_square // 40)
    scale = 0.3 * m / cv2.getTextSize("x", font, 1.0, thick)[0][1]
    arrow, gap = int(1.5 * px_per_square), m // 2
    cv2.arrowedLine(sheet, (m, gap), (m + arrow, gap), 0, thick, tipLength=0.1)
    cv2.arrowedLine(sheet, (gap, m), (gap, m + arrow), 0, thick, tipLength=0.1)
    cv2.putText(sheet, "x", (m + arrow + gap // 2, gap + gap // 3), font, scale, 0, thick)
    cv2.putText(sheet, "y", (gap - gap // 3, m + arrow + gap), font, scale, 0, thick)

    lines = [
        f"ChArUco {spec.squares_x}x{spec.squares_y}, {spec.dictionary}, square {spec.square_m * 1000:.1f} "
        f"mm, marker {spec.marker_m * 1000:.1f} mm. Origin: the board's top-left corner.",
        f"Print at 100% scale (no fit to page); one square must measure {spec.square_m * 1000:.1f} mm.",
    ]
    widest = max(cv2.getTextSize(line, font, 1.0, thick)[0][0] for line in lines)
    scale = min(scale, 0.95 * width / widest)
    for i, line in enumerate(lines):
        cv2.putText(sheet, line, (m, m + height + int((i + 1) * 0.42 * m)), font, scale, 0, thick)
    return sheet


def write_board(spec: BoardSpec, png_path: str | Path, dpi: float = 300.0) -> tuple[Path, Path]:
    """Write the printable board PNG (with its print resolution) and its parameters as JSON.

    The PNG's resolution tag makes a 100%-scale print come out at ``spec.square_m`` per square: squares
    are whole pixels, so the written resolution is adjusted from ``dpi`` by under 0.3%.

    Returns:
        (png_path, json_path); the JSON (``BoardSpec.save``) sits next to the PNG with suffix ``.json``.
    """
    from PIL import Image

    px_per_square = round(spec.square_m * 1000 / _MM_PER_INCH * dpi)
    sheet = render_board_sheet(spec, px_per_square)
    exact_dpi = px_per_square / (spec.square_m * 1000 / _MM_PER_INCH)
    png_path = Path(png_path)
    Image.fromarray(sheet).save(png_path, dpi=(exact_dpi, exact_dpi))
    json_path = png_path.with_suffix(".json")
    spec.save(json_path)
    return png_path, json_path


@dataclass(frozen=True)
class BoardDetection:
    """ChArUco corners found in one image.

    Attributes:
        ids: (N,) int ChArUco corner ids.
        image_points: (N, 2) float64 corner pixels (u, v).
        object_points: (N, 3) float64 the same corners in the board frame, metres (z = 0).
        image_size: (width, height) of the image, pixels.
    """

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    image_size: tuple[int, int]


def _gray(image: np.ndarray, source: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise CalibrationError(
            f"Image {source}: dtype {image.dtype}, expected uint8. Convert it first (values 0-255)."
        )
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise CalibrationError(f"Image {source}: shape {image.shape}, expected (H, W) or (H, W, 3).")


def _refine_corners(gray: np.ndarray, corners: np.ndarray, marker_corners: list[np.ndarray]) -> np.ndarray:
    """Re-run sub-pixel refinement on ChArUco corners, each with the largest window free of markers.

    OpenCV up to 4.13 returns ChArUco corners shifted by about +0.5 px (opencv/opencv#25539); refining
    again with ``cornerSubPix`` removes the shift and is harmless on versions without it. A window
    half-size of d / sqrt(2), d being the distance to the nearest marker corner (markers sit diagonally
    from a chessboard corner), keeps marker edges out of the window.
    """
    corners = corners.reshape(-1, 2).astype(np.float32)
    markers = np.concatenate([m.reshape(-1, 2) for m in marker_corners]).astype(np.float32)
    nearest = np.linalg.norm(corners[:, None, :] - markers[None, :, :], axis=2).min(axis=1)
    half = np.clip(np.floor(nearest / np.sqrt(2.0)), 2, 12).astype(int)
    refined = corners.copy()
    for h in np.unique(half):
        sel = half == h
        pts = corners[sel].reshape(-1, 1, 2).copy()
        win = (int(h), int(h))
        refined[sel] = cv2.cornerSubPix(gray, pts, win, (-1, -1), _SUBPIX_CRITERIA).reshape(-1, 2)
    return refined


def detect_board(
    image: np.ndarray, spec: BoardSpec, source: str = "image", min_corners: int = MIN_CORNERS
) -> BoardDetection:
    """Find the ChArUco corners of ``spec`` in one image.

    Args:
        image: (H, W) grey or (H, W, 3) colour uint8 image.
        spec: the board that was printed.
        source: the image's name, for error messages.
        min_corners: fewest corners accepted.

    Raises:
        BoardNotFound: fewer than ``min_corners`` corners were found.
    """
    gray = _gray(image, source)
    board = spec.board()
    corners, ids, marker_corners, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    found = 0 if ids is None else len(ids)
    if found < min_corners:
        raise BoardNotFound(
            f"Image {source}: found {found} ChArUco corners, need {min_corners}. Make sure the whole board "
            "is in view, sharp and evenly lit (no glare), and that the board file matches the printed board "
            f"({spec.squares_x}x{spec.squares_y} squares, {spec.dictionary})."
        )
    corners = _refine_corners(gray, corners, marker_corners)
    obj, img = board.matchImagePoints(corners.reshape(-1, 1, 2), ids)
    return BoardDetection(
        ids=ids.reshape(-1).astype(int),
        image_points=img.reshape(-1, 2).astype(np.float64),
        object_points=obj.reshape(-1, 3).astype(np.float64),
        image_size=(gray.shape[1], gray.shape[0]),
    )


def _coverage(detections: list[BoardDetection], size: tuple[int, int]) -> float:
    """Fraction of the COVERAGE_GRID x COVERAGE_GRID image cells that contain a detected corner."""
    pts = np.concatenate([d.image_points for d in detections])
    cells = np.floor(pts / np.asarray(size, dtype=np.float64) * COVERAGE_GRID).clip(0, COVERAGE_GRID - 1)
    return len({(int(a), int(b)) for a, b in cells}) / COVERAGE_GRID**2


@dataclass(frozen=True)
class IntrinsicsResult:
    """A ChArUco intrinsics calibration and its quality.

    Attributes:
        intrinsics: the colour stream's size, K (pixels) and distortion.
        rms_px: RMS reprojection error over all corners of all used views, pixels.
        per_view_rms_px: image name -> RMS reprojection error of that view, pixels.
        skipped: image name -> why it was not used (board not found).
        focal_std_rel: one-sigma uncertainty of fx estimated by OpenCV, relative to fx.
        coverage: fraction of the image's 8x8 grid cells that hold a detected corner.
        warnings: human-readable quality warnings (empty when all figures are good).
    """

    intrinsics: CameraIntrinsics
    rms_px: float
    per_view_rms_px: dict[str, float]
    skipped: dict[str, str]
    focal_std_rel: float
    coverage: float
    warnings: list[str]


def calibrate_intrinsics(
    images: Mapping[str, np.ndarray], spec: BoardSpec, fix_k3: bool = True
) -> IntrinsicsResult:
    """Calibrate K and distortion from several views of the board.

    Args:
        images: image name -> (H, W[, 3]) uint8 image, all the same size; views should tilt the board by
            20-45 degrees in different directions and bring it near every image corner.
        spec: the printed board.
        fix_k3: keep the sixth-order radial term k3 at zero (stable with few views; set False for
            wide-angle lenses with strong distortion).

    Raises:
        CalibrationError: images of different sizes, or fewer than MIN_INTRINSICS_VIEWS views with the board.
    """
    detections: dict[str, BoardDetection] = {}
    skipped: dict[str, str] = {}
    size: tuple[int, int] | None = None
    for name, image in images.items():
        try:
            det = detect_board(image, spec, source=name)
        except BoardNotFound as e:
            skipped[name] = str(e)
            continue
        if size is None:
            size = det.image_size
        elif det.image_size != size:
            raise CalibrationError(
                f"Image {name}: size {det.image_size[0]}x{det.image_size[1]} differs from the first image's "
                f"{size[0]}x{size[1]}. Calibrate each stream resolution separately."
            )
        detections[name] = det
    if len(detections) < MIN_INTRINSICS_VIEWS:
        raise CalibrationError(
            f"Intrinsics: the board was found in {len(detections)} of {len(images)} images, need at least "
            f"{MIN_INTRINSICS_VIEWS} (better {RECOMMENDED_INTRINSICS_VIEWS}-20). Take more images with the "
            "whole board in view at different tilts and positions."
        )
    assert size is not None
    names = list(detections)
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, rvecs, _, std_intr, _, per_view = cv2.calibrateCameraExtended(
        [detections[n].object_points.astype(np.float32) for n in names],
        [detections[n].image_points.astype(np.float32) for n in names],
        size,
        None,
        None,
        flags=flags,
    )
    tilts = [np.degrees(np.arccos(abs(cv2.Rodrigues(r)[0][2, 2]))) for r in rvecs]
    tilted = sum(t >= MIN_TILT_DEG for t in tilts)
    if tilted == 0:
        raise CalibrationError(
            "Intrinsics: every view shows the board nearly square to the camera (largest tilt "
            f"{max(tilts):.0f} degrees), which leaves the focal length undetermined. Add views tilting the "
            "board by 20-45 degrees."
        )
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)[:5]
    intrinsics = CameraIntrinsics(width=size[0], height=size[1], K=np.asarray(K, dtype=np.float64), dist=dist)
    focal_std_rel = float(std_intr.reshape(-1)[0] / K[0, 0])
    coverage = _coverage(list(detections.values()), size)
    warnings = []
    if rms > MAX_GOOD_RMS_PX:
        warnings.append(
            f"RMS reprojection error {rms:.2f} px is above {MAX_GOOD_RMS_PX} px: check the per-image errors, "
            "drop blurred images, and make sure the board is flat."
        )
    if len(detections) < RECOMMENDED_INTRINSICS_VIEWS:
        warnings.append(
            f"Only {len(detections)} usable views; {RECOMMENDED_INTRINSICS_VIEWS}-20 give a stabler result."
        )
    if focal_std_rel > MAX_GOOD_FOCAL_STD or tilted < MIN_TILTED_VIEWS:
        warnings.append(
            f"The focal length is weakly constrained ({tilted} views tilt the board {MIN_TILT_DEG:.0f} "
            f"degrees or more, uncertainty {100 * focal_std_rel:.2f}%): tilt the board more (20-45 degrees) "
            "in different directions."
        )
    if coverage < MIN_COVERAGE:
        warnings.append(
            f"Corners reached {100 * coverage:.0f}% of the image: bring the board near the image edges and "
            "corners."
        )
    return IntrinsicsResult(
        intrinsics=intrinsics,
        rms_px=float(rms),
        per_view_rms_px={n: float(e) for n, e in zip(names, np.asarray(per_view).reshape(-1), strict=True)},
        skipped=skipped,
        focal_std_rel=focal_std_rel,
        coverage=coverage,
        warnings=warnings,
    )


@dataclass(frozen=True)
class BoardPose:
    """The board's pose in one view.

    Attributes:
        T_cam_board: (4, 4) board frame -> camera frame (OpenCV axes), metres.
        rms_px: RMS reprojection error of the detected corners under this pose, pixels.
        detection: the corners it was estimated from.
    """

    T_cam_board: np.ndarray
    rms_px: float
    detection: BoardDetection


def board_pose_from_detection(
    detection: BoardDetection, intrinsics: CameraIntrinsics, source: str = "image"
) -> BoardPose:
    """Solve the board pose (planar PnP, then Levenberg-Marquardt refinement) from detected corners.

    Raises:
        CalibrationError: the image size differs from the calibration's, or the corners are collinear.
    """
    if detection.image_size != (intrinsics.width, intrinsics.height):
        raise CalibrationError(
            f"Image {source}: size {detection.image_size[0]}x{detection.image_size[1]} differs from the "
            f"calibrated {intrinsics.width}x{intrinsics.height}. Use images from the calibrated stream "
            "resolution."
        )
    obj = detection.object_points
    spread = np.linalg.svd(obj[:, :2] - obj[:, :2].mean(axis=0), compute_uv=False)
    if spread[1] < 1e-6:
        raise CalibrationError(
            f"Image {source}: the detected corners lie on one line. Show more of the board."
        )
    ok, rvecs, tvecs, _ = cv2.solvePnPGeneric(
        obj, detection.image_points, intrinsics.K, intrinsics.dist, flags=cv2.SOLVEPNP_IPPE
    )
    if not ok:
        raise CalibrationError(f"Image {source}: the board pose could not be solved. Retake the image.")
    rvec, tvec = cv2.solvePnPRefineLM(
        obj, detection.image_points, intrinsics.K, intrinsics.dist, rvecs[0], tvecs[0]
    )
    T = rigid(cv2.Rodrigues(rvec)[0], tvec)
    err = project(obj, T, intrinsics) - detection.image_points
    return BoardPose(T_cam_board=T, rms_px=float(np.sqrt((err**2).sum(axis=1).mean())), detection=detection)


def estimate_board_pose(
    image: np.ndarray, spec: BoardSpec, intrinsics: CameraIntrinsics, source: str = "image"
) -> BoardPose:
    """Detect the board in ``image`` and return its pose in the camera frame (see :class:`BoardPose`)."""
    return board_pose_from_detection(detect_board(image, spec, source=source), intrinsics, source=source)
