"""Geometry of Attention-DP3's observation: depth -> point cloud -> tri-field attention (paper 3.2, 3.3).

Small pure functions, batched in torch so the same code runs on CPU and CUDA. Conventions:
- camera frames use OpenCV axes (x right, y down, z forward), metres;
- ``T_a_b`` is a (4, 4) rigid transform mapping coordinates in frame ``b`` to frame ``a``;
- the robot base frame is the frame the calibration's ``T_base_color`` maps into;
- pixel ``(u, v)`` is column ``u``, row ``v``; pixel centres sit at integer coordinates.
"""

from __future__ import annotations

import cv2
import fpsample
import numpy as np
import torch
from torch import Tensor

# The tri-field channels, in the order of the last axis of every (N, 3) fields tensor: the paper's
# symbol and the name the viewer shows.
FIELDS = {"T": "targetness", "I": "saliency", "B": "backgroundness"}
FIELD_NAMES = tuple(FIELDS.values())
FIELD_CHANNELS = {symbol: channel for channel, symbol in enumerate(FIELDS)}


def depth_to_metres(depth: Tensor, unit_m: float, max_range_m: float) -> Tensor:
    """Convert a depth image to metres and zero every invalid pixel.

    Args:
        depth: (..., H, W) raw depth of any real dtype (uint16 sensor units, or float in a dataset's unit).
        unit_m: metres per unit of ``depth`` (0.001 for millimetres).
        max_range_m: readings beyond this range are dropped.

    Returns:
        (..., H, W) float32 metres; 0 marks an invalid pixel (0, negative, NaN, inf or beyond range).
    """
    # uint16 tensors support neither comparisons nor most arithmetic in torch: cast first.
    metres = depth.to(torch.float32) * float(unit_m)
    valid = torch.isfinite(metres) & (metres > 0) & (metres <= max_range_m)
    return torch.where(valid, metres, torch.zeros_like(metres))


def pixel_rays(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> np.ndarray:
    """Viewing rays of every pixel of a (possibly distorted) pinhole camera.

    Args:
        K: (3, 3) camera matrix in pixels.
        dist: (5,) OpenCV distortion coefficients.
        width, height: image size in pixels.

    Returns:
        (H * W, 3) float32 rays ``(x, y, 1)`` in the camera frame, row-major over pixels, such that a
        pixel with z-depth ``d`` back-projects to ``d * ray``.
    """
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    normalised = cv2.undistortPoints(pixels, K.astype(np.float64), dist.astype(np.float64)).reshape(-1, 2)
    return np.concatenate([normalised, np.ones((normalised.shape[0], 1))], axis=-1).astype(np.float32)


def backproject_to_base(depth_m: Tensor, rays_t: Tensor, T_base_depth: Tensor) -> Tensor:
    """Back-project a z-depth image and express the points in the robot base frame.

    Points are kept in a column layout, ``(3, H * W)``: the per-axis rows are contiguous, which makes
    the transform one small matmul and the crop six comparisons on contiguous vectors (about 3x faster
    than the ``(N, 3)`` layout for a 640x480 frame).

    Args:
        depth_m: (H, W) metres, 0 where invalid.
        rays_t: (3, H * W) rays from :func:`pixel_rays`, transposed, same device.
        T_base_depth: (4, 4) depth camera -> robot base frame.

    Returns:
        (3, H * W) points in the base frame, metres, row-major over pixels (an invalid pixel gives the
        depth camera's origin).
    """
    return T_base_depth[:3, :3] @ (rays_t * depth_m.reshape(1, -1)) + T_base_depth[:3, 3:]


def transform_points(points: Tensor, T: Tensor) -> Tensor:
    """Apply a rigid transform: (..., N, 3) points in frame b -> frame a with ``T = T_a_b`` (4, 4)."""
    return points @ T[:3, :3].transpose(0, 1) + T[:3, 3]


def box_distance_range(origin: np.ndarray, box_min, box_max) -> tuple[float, float]:
    """Distances from ``origin`` (3,) to the nearest point and to the farthest corner of an axis-aligned
    box ``[box_min, box_max]`` (3,) each, all in one frame, metres. The nearest is 0 inside the box."""
    origin = np.asarray(origin, dtype=np.float64)
    lo, hi = np.asarray(box_min, dtype=np.float64), np.asarray(box_max, dtype=np.float64)
    near = float(np.linalg.norm(origin - np.clip(origin, lo, hi)))
    far = float(np.linalg.norm(np.maximum(np.abs(origin - lo), np.abs(origin - hi))))
    return near, far


def in_box_columns(points_t: Tensor, box_min: Tensor, box_max: Tensor) -> Tensor:
    """(M,) bool: columns of (3, M) points inside the axis-aligned box [box_min, box_max] (3,), inclusive."""
    inside = (points_t[0] >= box_min[0]) & (points_t[0] <= box_max[0])
    for axis in (1, 2):
        inside &= (points_t[axis] >= box_min[axis]) & (points_t[axis] <= box_max[axis])
    return inside


def dense_points(points_t: Tensor, voxel_m: float, min_points: int) -> Tensor:
    """(M,) bool: the columns of (3, M) points whose cubic voxel of edge ``voxel_m`` (metres, on a grid
    aligned with the frame's axes) holds at least ``min_points`` of them.

    A surface seen by the camera fills its voxels with many points (a 1 cm voxel of a surface 0.6 m
    from a 320x240 camera holds about 25); stereo speckle that noise lifts above the crop's floor
    scatters one or two points over a voxel, and would make farthest point sampling spend its samples on
    them. Written by hand: a voxel occupancy count is a sort of integer keys, while the well-kept
    outlier filters (Open3D's radius and statistical ones) would add a large dependency for this.
    """
    cells = torch.floor(points_t / voxel_m).to(torch.int64)
    cells -= cells.amin(dim=1, keepdim=True)
    span = cells.amax(dim=1) + 1
    keys = (cells[0] * span[1] + cells[1]) * span[2] + cells[2]
    _, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    return counts[inverse] >= min_points


def even_subset(count: int, cap: int, device: torch.device | str = "cpu") -> Tensor:
    """Indices of ``min(count, cap)`` evenly spaced elements of ``range(count)`` (deterministic)."""
    if count <= cap:
        return torch.arange(count, device=device)
    return torch.div(torch.arange(cap, device=device) * count, cap, rounding_mode="floor")


def farthest_point_sample(points: Tensor, num_samples: int) -> Tensor:
    """Exact farthest point sampling of one cloud, deterministic.

    Args:
        points: (M, 3) points, M >= 1.
        num_samples: N, the number of indices to return.

    Returns:
        (N,) int64 indices into ``points``. When M < N every point is taken and the list is filled by
        cycling through them again (repeated points, never zeros). On CPU this uses fpsample's
        bucket-KD-tree QuickFPS (exact, from its own deterministic start point); on other devices a
        batched torch loop (:func:`farthest_point_sample_batched`) started at index 0.
    """
    count = points.shape[0]
    if count == 0:
        raise ValueError("farthest_point_sample: the point cloud is empty")
    if count <= num_samples:
        return torch.arange(num_samples, device=points.device) % count
    if points.device.type == "cpu":
        # No torch library ships an exact FPS that is fast on CPU (a torch loop is ~50x slower):
        # fpsample's QuickFPS is exact and takes a few ms for 16k points. h=5 (32-point buckets) was
        # the fastest setting measured for 10k-30k points.
        height = max(1, min(5, int(np.log2(count)) - 1))
        idx = fpsample.bucket_fps_kdline_sampling(points.numpy(), num_samples, h=height, start_idx=0)
        return torch.from_numpy(idx.astype(np.int64))
    lengths = torch.tensor([count], device=points.device)
    return farthest_point_sample_batched(points.unsqueeze(0), lengths, num_samples)[0]


def farthest_point_sample_batched(points: Tensor, lengths: Tensor, num_samples: int) -> Tensor:
    """Exact farthest point sampling of a padded batch of clouds, started at index 0 of each cloud.

    Args:
        points: (B, M, 3) clouds; cloud b uses its first ``lengths[b]`` rows, the rest is padding.
        lengths: (B,) int64, each at least ``num_samples``.
        num_samples: N.

    Returns:
        (B, N) int64 indices; identical to the textbook loop (argmax ties go to the lowest index).
    """
    batch, count, _ = points.shape
    arange = torch.arange(batch, device=points.device)
    valid = torch.arange(count, device=points.device) < lengths.unsqueeze(1)
    nearest = torch.where(valid, torch.full((batch, count), float("inf"), device=points.device), -1.0)
    indices = torch.zeros(batch, num_samples, dtype=torch.long, device=points.device)
    last = torch.zeros(batch, dtype=torch.long, device=points.device)
    for k in range(num_samples):
        indices[:, k] = last
        delta = points - points[arange, last].unsqueeze(1)
        nearest = torch.minimum(nearest, (delta * delta).sum(-1))
        last = nearest.argmax(dim=-1)
    return indices


def project_points(
    points_cam: Tensor, K: Tensor, dist: Tensor, width: int, height: int
) -> tuple[Tensor, Tensor]:
    """Project points into a pinhole camera with OpenCV's 5-coefficient distortion, nearest pixel.

    Written in torch (rather than ``cv2.projectPoints``, numpy-only) so it runs batched on the policy's
    device; tests check it against OpenCV.

    Args:
        points_cam: (..., N, 3) points in the camera frame, metres.
        K: (3, 3) camera matrix; dist: (5,) ``[k1, k2, p1, p2, k3]``.
        width, height: image size in pixels.

    Returns:
        ``(uv, visible)``: (..., N, 2) int64 pixel ``(u, v)`` rounded to the nearest pixel (clamped into
        the image; only meaningful where visible) and (..., N) bool, False for points behind the camera
        (z <= 1 mm) or projecting outside the image.
    """
    z = points_cam[..., 2]
    in_front = z > 1e-3
    safe_z = torch.where(in_front, z, torch.ones_like(z))
    x = points_cam[..., 0] / safe_z
    y = points_cam[..., 1] / safe_z
    k1, k2, p1, p2, k3 = dist.unbind(-1)
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = torch.round(K[0, 0] * xd + K[0, 1] * yd + K[0, 2])
    v = torch.round(K[1, 1] * yd + K[1, 2])
    visible = (
        in_front & torch.isfinite(u) & torch.isfinite(v) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    )
    uv = torch.stack([u.clamp(0, width - 1), v.clamp(0, height - 1)], dim=-1).nan_to_num(0).long()
    return uv, visible


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """The tight xyxy pixel box ``(4,)`` float32 of an ``(H, W)`` bool or {0, 1} mask (``x1, y1``
    exclusive), or None when the mask is empty."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float32)


def grow_box(box: np.ndarray, margin: float, width: int, height: int) -> np.ndarray:
    """An xyxy pixel box grown by ``margin`` of its width and height on each side, clipped to a
    ``width`` x ``height`` image: ``(4,)`` float32."""
    x0, y0, x1, y1 = (float(v) for v in box)
    dx, dy = margin * (x1 - x0), margin * (y1 - y0)
    return np.array(
        [max(0.0, x0 - dx), max(0.0, y0 - dy), min(float(width), x1 + dx), min(float(height), y1 + dy)],
        dtype=np.float32,
    )


def mask_distance_field(mask: np.ndarray) -> np.ndarray:
    """Normalised Euclidean distance transform inside a binary mask (the paper's D(u, v)).

    Uses OpenCV's exact (``DIST_MASK_PRECISE``) transform, its values rounded to the correctly rounded
    root of their integer squared distance, so one mask always gives the same bits. The image border
    counts as background (the mask is padded with one background pixel), so a mask covering the whole
    image gives finite distances instead of OpenCV's 1.8e19 sentinel. Only the mask's bounding box (plus
    that one-pixel ring) is transformed: for a pixel inside the box, clamping any background pixel into
    the ring gives a background pixel at most as far, so the result equals the whole-image transform.

    Args:
        mask: (H, W) bool or {0, 1} array.

    Returns:
        (H, W) float32 in [0, 1]: distance to the nearest background pixel divided by its maximum; all
        zeros for an empty mask.
    """
    field = np.zeros(mask.shape, dtype=np.float32)
    box = mask_box(mask)
    if box is None:
        return field
    c0, r0, c1, r1 = box.astype(int)
    crop = np.pad(mask[r0:r1, c0:c1].astype(np.uint8), 1)
    distance = cv2.distanceTransform(crop, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    # The exact transform's values are square roots of integers, but OpenCV (4.13 on x86) returns some
    # of them one float32 ulp off on some calls and not on others, for the same mask: fields, and so
    # training from one dataset, did not repeat run to run. Snap to the integer squared distance and take
    # a correctly rounded root (exact up to about 1400 px from the background: one ulp off moves d^2 by
    # 2.4e-7 d^2 px^2, under 0.5).
    distance = np.sqrt(np.rint(np.square(distance, dtype=np.float64))).astype(np.float32)
    field[r0:r1, c0:c1] = distance / distance.max()
    return field


def lookup(image: Tensor, uv: Tensor, visible: Tensor) -> Tensor:
    """Nearest-pixel lookup: ``image[v, u]`` for (..., N, 2) ``uv`` in an (H, W) image, 0 where not
    visible."""
    values = image[uv[..., 1], uv[..., 0]]
    return torch.where(visible, values, torch.zeros_like(values))


def near_points(points: Tensor, reference: Tensor, radius_m: float) -> Tensor:
    """Which points lie within ``radius_m`` of any reference point.

    Args:
        points: (N, 3) points, metres.
        reference: (M, 3) points in the same frame, metres; M may be 0 (then no point is near).
        radius_m: the distance bound, metres.

    Returns:
        (N,) bool.
    """
    if reference.shape[0] == 0:
        return torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    return torch.cdist(points, reference).amin(dim=1) <= radius_m


def tri_field(lifted_mask: Tensor, saliency: Tensor) -> Tensor:
    """The three attention fields of paper eqs. 3-5.

    Args:
        lifted_mask: (..., N) m_i in {0, 1}.
        saliency: (..., N) D(u_i, v_i) in [0, 1].

    Returns:
        (..., N, 3) float32: targetness ``m``, intra-target saliency ``m * D``, backgroundness ``1 - m``.
    """
    m = lifted_mask.to(torch.float32)
    return torch.stack([m, m * saliency.to(torch.float32), 1.0 - m], dim=-1)
