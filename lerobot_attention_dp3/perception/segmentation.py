"""Target segmentation: one binary mask per RGB frame, from a text prompt or a colour.

Mask contract (every :class:`Segmenter`)::

    masks = segmenter.segment(images, prompts)      # (B, H, W) numpy bool, True = target

``images`` is either a ``(B, H, W, 3)`` uint8 numpy array (RGB, as LeRobot datasets and cameras store
frames) or a ``(B, 3, H, W)`` floating torch tensor with values in [0, 1] (RGB, as LeRobot batches carry
them; any device). ``prompts`` holds one text prompt per image, or a single prompt for the whole batch.
The result is always a CPU numpy bool array with the images' height and width: one mask per image, the
single target object (not the union of every detection). ``(H, W, 3)`` single images must be given as
a batch of one.

Two runtime outcomes are kept apart. **Nothing found** is an expected result: the affected images get
an all-False mask, :attr:`Segmenter.failures` grows by their number and a warning is logged, at most
once per ``warn_interval_s`` seconds per segmenter. **An error** (the model raised: CUDA out of memory,
a broken checkpoint, a mis-shaped ground-truth mask) is never turned into an empty mask: ``segment``
raises :class:`SegmentationError` (the original exception is its ``__cause__``) after counting the images
in :attr:`Segmenter.errors` and recording :attr:`Segmenter.last_error`; the caller decides what to do
(the rollout reuses the last good mask for a bounded time, then holds the arm). Inputs that break the
contract above (wrong shape, dtype or number of prompts) are programming errors and raise
``ValueError``; configuration errors (a missing model folder, an unknown colour) raise
:class:`SegmenterConfigError` when the segmenter is built.

In datasets the mask is stored as an ``image`` feature ``observation.images.<camera>_mask`` with three
equal uint8 channels, 255 = target: see :func:`masks_to_dataset_images` and :func:`as_bool_masks`.
"""

from __future__ import annotations

import logging
import math
import re
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
import torch

from .geometry import grow_box, mask_box

logger = logging.getLogger(__name__)

DEFAULT_DETECTOR = "IDEA-Research/grounding-dino-tiny"
DEFAULT_SAM = "facebook/sam2.1-hiera-tiny"

# HSV presets: hue range in degrees [0, 360) (lo > hi wraps through 0, as red does), saturation and value
# ranges as fractions [0, 1].
HSV_COLORS: dict[str, dict[str, tuple[float, float]]] = {
    "red": {"hue": (340.0, 20.0), "saturation": (0.5, 1.0), "value": (0.2, 1.0)},
    "orange": {"hue": (20.0, 40.0), "saturation": (0.5, 1.0), "value": (0.2, 1.0)},
    "yellow": {"hue": (45.0, 70.0), "saturation": (0.5, 1.0), "value": (0.2, 1.0)},
    "green": {"hue": (80.0, 160.0), "saturation": (0.4, 1.0), "value": (0.2, 1.0)},
    "blue": {"hue": (190.0, 260.0), "saturation": (0.4, 1.0), "value": (0.2, 1.0)},
    "purple": {"hue": (265.0, 320.0), "saturation": (0.4, 1.0), "value": (0.2, 1.0)},
}

_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*(/[A-Za-z0-9][\w.-]*)?$")


class SegmenterConfigError(ValueError):
    """A segmenter cannot be built as configured (missing model folder, wrong model, bad setting)."""


# ----------------------------------------------------------------------------------------------------
# Conversions between the image and mask formats in use


def as_uint8_images(images: np.ndarray | torch.Tensor) -> np.ndarray:
    """Bring a batch of RGB images to ``(B, H, W, 3)`` uint8 numpy.

    Args:
        images: ``(B, H, W, 3)`` uint8 numpy, or ``(B, 3, H, W)`` floating torch in [0, 1] (values are
            clamped to [0, 1] and rounded to the nearest of 256 levels).

    Raises:
        ValueError: for any other type, dtype or shape.
    """
    if isinstance(images, np.ndarray):
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"numpy images must be (B, H, W, 3) uint8, got {images.shape} {images.dtype}")
        return images
    if isinstance(images, torch.Tensor):
        if not images.is_floating_point() or images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(
                "torch images must be (B, 3, H, W) floating in [0, 1], "
                f"got {tuple(images.shape)} {images.dtype}"
            )
        scaled = (images.detach().float().clamp(0.0, 1.0) * 255.0).round().to(torch.uint8)
        return scaled.permute(0, 2, 3, 1).contiguous().cpu().numpy()
    raise ValueError(f"images must be a numpy array or a torch tensor, got {type(images).__name__}")


def as_bool_masks(masks: np.ndarray | torch.Tensor) -> np.ndarray:
    """Bring a batch of masks in any of the formats in use to ``(B, H, W)`` numpy bool.

    Accepted: bool ``(B, H, W)`` (numpy or torch); numpy uint8 ``(B, H, W)`` or ``(B, H, W, C)``
    (dataset storage, 255 = target, a pixel is target when its first channel exceeds 127); torch uint8
    ``(B, H, W)`` or ``(B, C, H, W)`` (same threshold); torch floating ``(B, H, W)`` or ``(B, C, H, W)``
    in [0, 1] (as LeRobot batches carry the stored mask; target where the first channel exceeds 0.5).

    Raises:
        ValueError: for any other type, dtype or shape.
    """
    if isinstance(masks, torch.Tensor):
        tensor = masks.detach()
        if tensor.ndim == 4:
            tensor = tensor[:, 0]
        if tensor.ndim != 3:
            raise ValueError(f"torch masks must be (B, H, W) or (B, C, H, W), got {tuple(masks.shape)}")
        if tensor.dtype == torch.bool:
            return tensor.cpu().numpy()
        if tensor.dtype == torch.uint8:
            return (tensor > 127).cpu().numpy()
        if tensor.is_floating_point():
            return (tensor > 0.5).cpu().numpy()
        raise ValueError(f"torch masks must be bool, uint8 or floating, got {masks.dtype}")
    if isinstance(masks, np.ndarray):
        array = masks[..., 0] if masks.ndim == 4 else masks
        if array.ndim != 3:
            raise ValueError(f"numpy masks must be (B, H, W) or (B, H, W, C), got {masks.shape}")
        if array.dtype == np.bool_:
            return array
        if array.dtype == np.uint8:
            return array > 127
        raise ValueError(f"numpy masks must be bool or uint8, got {masks.dtype}")
    raise ValueError(f"masks must be a numpy array or a torch tensor, got {type(masks).__name__}")


def masks_to_dataset_images(masks: np.ndarray) -> np.ndarray:
    """``(B, H, W)`` bool masks -> ``(B, H, W, 3)`` uint8 with three equal channels, 255 = target.

    This is how ``observation.images.<camera>_mask`` is stored (LeRobot cannot write one-channel
    images that are not depth maps).
    """
    return np.repeat(np.where(masks, np.uint8(255), np.uint8(0))[..., None], 3, axis=-1)


# ----------------------------------------------------------------------------------------------------
# Interface


class SegmentationError(RuntimeError):
    """The segmenter raised while segmenting a batch (not "nothing found"); ``__cause__`` is the error."""


class _RateLimitedWarning:
    """Log a warning at most once per ``interval_s`` seconds, counting the ones held back."""

    def __init__(self, interval_s: float):
        self.interval_s = interval_s
        self._last = -math.inf
        self._held_back = 0

    def __call__(self, message: str) -> None:
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self._held_back += 1
            return
        if self._held_back:
            message += f" ({self._held_back} similar warnings held back since the last one)"
        logger.warning(message)
        self._last = now
        self._held_back = 0


class Segmenter(ABC):
    """One binary target mask per RGB image (see the module docstring for the full contract).

    Attributes:
        images: images segmented so far (successful or not).
        failures: images in which nothing was found (all-False masks).
        errors: images whose segmentation raised (:class:`SegmentationError`, no mask returned).
        last_error: ``"<ExceptionType>: <message>"`` of the latest exception, or None.
    """

    kind: ClassVar[str]
    # Whether an all-False mask means "nothing found" (a failure) or is the intended output.
    empty_is_failure: ClassVar[bool] = True

    def __init__(self, warn_interval_s: float = 30.0):
        self.images = 0
        self.failures = 0
        self.errors = 0
        self.last_error: str | None = None
        self._warn_missing = _RateLimitedWarning(warn_interval_s)

    @property
    def config(self) -> dict[str, Any]:
        """JSON-serialisable settings that determine the masks (recorded by the annotation command)."""
        return {"kind": self.kind}

    def reset(self) -> None:  # noqa: B027 (a hook: stateless segmenters keep nothing to forget)
        """Forget what earlier images left behind (a new episode)."""

    def segment(
        self,
        images: np.ndarray | torch.Tensor,
        prompts: Sequence[str],
        *,
        given_masks: np.ndarray | torch.Tensor | None = None,
    ) -> np.ndarray:
        """Segment the target in each image.

        Args:
            images: ``(B, H, W, 3)`` uint8 numpy or ``(B, 3, H, W)`` floating torch in [0, 1], RGB.
            prompts: ``B`` text prompts, or one for all images (ignored by segmenters that need none).
            given_masks: masks that come with the observation (simulator ground truth), in any format
                :func:`as_bool_masks` accepts; only :class:`GroundTruthSegmenter` reads them.

        Returns:
            ``(B, H, W)`` numpy bool, True on the target; all False where nothing was found.

        Raises:
            SegmentationError: when the segmenter raised on this batch (counted in ``errors``).
            ValueError: if ``images`` or ``prompts`` break the contract.
        """
        frames = as_uint8_images(images)
        batch = frames.shape[0]
        if isinstance(prompts, str):
            raise ValueError("prompts must be a sequence of strings, not a single string")
        prompt_list = [str(p) for p in prompts]
        if len(prompt_list) == 1 and batch != 1:
            prompt_list *= batch
        if len(prompt_list) != batch:
            raise ValueError(f"got {len(prompt_list)} prompts for {batch} images (give 1 or {batch})")

        self.images += batch
        empty = np.zeros(frames.shape[:3], dtype=bool)
        if batch == 0:
            return empty
        try:
            masks = np.asarray(self._segment(frames, prompt_list, given_masks), dtype=bool)
            if masks.shape != empty.shape:
                raise RuntimeError(f"{type(self).__name__} returned masks of shape {masks.shape}")
        except Exception as error:
            self.errors += batch
            self.last_error = f"{type(error).__name__}: {error}"
            raise SegmentationError(
                f"{type(self).__name__} raised on a batch of {batch} images ({self.last_error})"
            ) from error
        if self.empty_is_failure:
            missing = ~masks.reshape(batch, -1).any(axis=1)
            if missing.any():
                self.failures += int(missing.sum())
                prompt = prompt_list[int(np.argmax(missing))]
                self._warn_missing(
                    f"{type(self).__name__} found nothing in {int(missing.sum())} of {batch} images "
                    f"(prompt {prompt!r}); their masks are empty ({self.failures} failed of {self.images} "
                    "images so far)"
                )
        return masks

    @abstractmethod
    def _segment(
        self, frames: np.ndarray, prompts: list[str], given_masks: np.ndarray | torch.Tensor | None
    ) -> np.ndarray:
        """``(B, H, W, 3)`` uint8 frames and ``B`` prompts -> ``(B, H, W)`` bool masks (may raise)."""


# ----------------------------------------------------------------------------------------------------
# Simple segmenters


class NoneSegmenter(Segmenter):
    """All-background masks, by design (no failure is counted): for policies run without fields."""

    kind = "none"
    empty_is_failure = False

    def _segment(self, frames, prompts, given_masks):
        return np.zeros(frames.shape[:3], dtype=bool)


class GroundTruthSegmenter(Segmenter):
    """Pass through the mask that comes with the observation (e.g. the simulator's ground truth).

    ``segment(images, prompts, given_masks=...)`` returns ``as_bool_masks(given_masks)``; a missing or
    mis-shaped ``given_masks`` is an error (:class:`SegmentationError`), an empty one a failure.
    """

    kind = "ground_truth"

    def _segment(self, frames, prompts, given_masks):
        if given_masks is None:
            raise RuntimeError("no mask in the observation (given_masks is None)")
        masks = as_bool_masks(given_masks)
        if masks.shape != frames.shape[:3]:
            raise RuntimeError(f"given masks are {masks.shape}, images {frames.shape[:3]}")
        return masks


class HsvSegmenter(Segmenter):
    """Colour thresholding in HSV: the target is the pixels whose hue, saturation and value are in range.

    Args:
        color: a preset of :data:`HSV_COLORS` giving the default ranges (``None``: all three ranges
            must be given).
        hue: ``(lo, hi)`` in degrees [0, 360]; ``lo > hi`` wraps through 0 (red: ``(340, 20)``).
        saturation: ``(lo, hi)`` as fractions [0, 1].
        value: ``(lo, hi)`` as fractions [0, 1].
        morph_kernel: side in pixels of the elliptical kernel of a morphological opening then closing
            that removes specks and fills pinholes; 0 or 1 disables it.
        largest_component: keep only the largest 8-connected component (the target is one object).
        min_area: masks with fewer target pixels than this count as "nothing found" (empty).
        warn_interval_s: see :class:`Segmenter`.

    Prompts are ignored. Valid only while no distractor has the target's colour.
    """

    kind = "hsv"

    def __init__(
        self,
        color: str | None = "red",
        *,
        hue: Sequence[float] | None = None,
        saturation: Sequence[float] | None = None,
        value: Sequence[float] | None = None,
        morph_kernel: int = 3,
        largest_component: bool = True,
        min_area: int = 0,
        warn_interval_s: float = 30.0,
    ):
        super().__init__(warn_interval_s)
        if color is not None and color not in HSV_COLORS:
            raise SegmenterConfigError(f"unknown HSV colour {color!r}; choose one of {sorted(HSV_COLORS)}")
        preset = HSV_COLORS[color] if color is not None else {}
        ranges = {"hue": hue, "saturation": saturation, "value": value}
        for name, given in ranges.items():
            if given is None and name not in preset:
                raise SegmenterConfigError(f"HSV range {name!r} missing: give it or a colour preset")
            ranges[name] = tuple(float(v) for v in (given if given is not None else preset[name]))
            if len(ranges[name]) != 2:
                raise SegmenterConfigError(f"HSV range {name!r} must be (lo, hi), got {ranges[name]}")
        (h_lo, h_hi), (s_lo, s_hi), (v_lo, v_hi) = ranges["hue"], ranges["saturation"], ranges["value"]
        if not (0.0 <= h_lo <= 360.0 and 0.0 <= h_hi <= 360.0):
            raise SegmenterConfigError(f"hue range must lie in [0, 360] degrees, got {ranges['hue']}")
        for name in ("saturation", "value"):
            lo, hi = ranges[name]
            if not 0.0 <= lo <= hi <= 1.0:
                raise SegmenterConfigError(f"{name} range must satisfy 0 <= lo <= hi <= 1, got {(lo, hi)}")
        if morph_kernel < 0 or min_area < 0:
            raise SegmenterConfigError("morph_kernel and min_area must be >= 0")
        self.color = color
        self.hue, self.saturation, self.value = ranges["hue"], ranges["saturation"], ranges["value"]
        self.morph_kernel = int(morph_kernel)
        self.largest_component = bool(largest_component)
        self.min_area = int(min_area)

        # OpenCV's *_FULL conversion maps the hue circle onto 0..255: one byte step is 360/256 degrees.
        sv_lo = (math.ceil(s_lo * 255), math.ceil(v_lo * 255))
        sv_hi = (math.floor(s_hi * 255), math.floor(v_hi * 255))
        lo_byte = math.ceil(h_lo * 256 / 360)
        hi_byte = min(math.floor(h_hi * 256 / 360), 255)
        hue_spans = [(lo_byte, hi_byte)] if h_lo <= h_hi else [(lo_byte, 255), (0, hi_byte)]
        self._bounds = [
            (np.array((h0, *sv_lo), np.uint8), np.array((h1, *sv_hi), np.uint8))
            for h0, h1 in hue_spans
            if h0 <= h1
        ]
        self._kernel = (
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self.morph_kernel, self.morph_kernel))
            if self.morph_kernel > 1
            else None
        )

    @property
    def config(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "hue": list(self.hue),
            "saturation": list(self.saturation),
            "value": list(self.value),
            "morph_kernel": self.morph_kernel,
            "largest_component": self.largest_component,
            "min_area": self.min_area,
        }

    def segment_frame(self, frame: np.ndarray) -> np.ndarray:
        """One ``(H, W, 3)`` uint8 RGB frame -> ``(H, W)`` bool mask (no failure accounting)."""
        hsv = cv2.cvtColor(frame, cv2.COLOR_RGB2HSV_FULL)
        mask = np.zeros(frame.shape[:2], np.uint8)
        for lo, hi in self._bounds:
            mask |= cv2.inRange(hsv, lo, hi)
        if self._kernel is not None:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
            mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, self._kernel)
        if self.largest_component:
            count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            if count > 1:
                largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
                mask = (labels == largest).astype(np.uint8)
        result = mask > 0
        if result.sum() < self.min_area:
            result[:] = False
        return result

    def _segment(self, frames, prompts, given_masks):
        return np.stack([self.segment_frame(frame) for frame in frames])


# ----------------------------------------------------------------------------------------------------
# Grounding DINO + SAM 2


def _resolve_model(name_or_path: str, what: str, default: str) -> str:
    """Return a local folder path or a Hub model id, raising for a folder that does not exist."""
    path = Path(name_or_path).expanduser()
    if path.exists():
        if not path.is_dir() or not (path / "config.json").is_file():
            raise SegmenterConfigError(
                f"{what} {path} is not a model folder (no config.json in it). Pass a folder written by "
                f"save_pretrained or `hf download <model id> --local-dir <folder>`, or a Hub id such as "
                f"{default}."
            )
        return str(path)
    if not _HUB_ID.match(name_or_path):
        raise SegmenterConfigError(
            f"{what} folder {path} does not exist. Download the model there first (`hf download {default} "
            f"--local-dir {path}`), fix the path, or pass a Hub id such as {default}."
        )
    return name_or_path


def _load_pretrained(loader, source: str, what: str, expected_types: set[str], **hub_kwargs):
    """``loader.from_pretrained(source)`` after checking the folder holds the expected model type."""
    from transformers import PreTrainedConfig

    offline_hint = (
        f"If {source!r} is meant to be a Hub id, check the spelling and revision, or download it while "
        f"online (`hf download {source}`) so the cache serves it offline (with local_files_only)."
    )
    try:
        config_dict, _ = PreTrainedConfig.get_config_dict(source, **hub_kwargs)
    except OSError as error:
        raise SegmenterConfigError(f"cannot load the {what} {source!r}: {error}. {offline_hint}") from error
    model_type = config_dict.get("model_type")
    if model_type not in expected_types:
        raise SegmenterConfigError(
            f"the {what} {source!r} is a {model_type!r} model, expected {' or '.join(sorted(expected_types))}"
        )
    try:
        return loader.from_pretrained(source, **hub_kwargs)
    except OSError as error:
        raise SegmenterConfigError(f"cannot load the {what} {source!r}: {error}. {offline_hint}") from error


class GroundedSam2Segmenter(Segmenter):
    """Text-prompted masks: Grounding DINO finds the best box for the prompt, SAM 2 segments inside it.

    Per image, the single highest-scoring Grounding DINO box whose score exceeds ``box_threshold`` is
    kept (clipped to the image); SAM 2 is prompted with that box and its single-mask output is
    thresholded at ``mask_threshold`` (logits) at full image resolution. Images without a box get an
    empty mask. Both models run batched, on CPU or CUDA, in inference mode. Only
    transformers' own classes are used: no code from a model repository ever runs (no
    ``trust_remote_code``).

    Args:
        detector: Grounding DINO as a local folder (written by ``save_pretrained`` or
            ``hf download --local-dir``) or a Hub id, resolved through the Hub cache.
        sam: SAM 2 (transformers format), same forms.
        detector_revision, sam_revision: Hub revision (branch, tag or commit) for Hub ids.
        local_files_only: never contact the Hub (use the cache or local folders only).
        device: ``"cuda"``, ``"cuda:1"``, ``"cpu"``...; default CUDA when available.
        dtype: ``"float32"``, or ``"float16"``/``"bfloat16"`` to run both models under autocast
            (weights stay float32).
        box_threshold: minimum Grounding DINO box score (max sigmoid over the prompt's tokens) in [0, 1].
        mask_threshold: SAM 2 mask logit above which a pixel is target.
        redetect_every: Grounding DINO runs on every ``redetect_every``-th call (1: every call, the
            default). In between, each image of the batch is *tracked*: SAM 2 alone is prompted with
            the box of that image's last mask, grown by ``track_margin`` of its size on each side, and an
            image whose tracked mask comes back empty is detected again in the same call. The detector
            is most of the cost (17.1 of 18.3 s a frame at the real models' size on a 2-core CPU,
            BENCHMARKS.md), so tracking cuts the mean cost per call towards SAM 2's. :meth:`reset`
            (a new episode) and a change of prompts or batch size detect again.
        track_margin: share of the last mask's box size added on each side of the tracked box, in
            [0, 1]; the target may move this much between two calls.
        warn_interval_s: see :class:`Segmenter`.

    Attributes:
        detections: images the detector has run on (``images`` minus the tracked ones).

    Prompts are lower-cased and end with a period, as Grounding DINO expects ("red cube."); give a
    short noun phrase for the target rather than a whole task sentence for best results.

    Raises:
        SegmenterConfigError: a model folder is missing or holds another model type, a Hub id is not
            cached while offline, or a setting is invalid.
    """

    kind = "grounded_sam2"

    def __init__(
        self,
        detector: str = DEFAULT_DETECTOR,
        sam: str = DEFAULT_SAM,
        *,
        detector_revision: str | None = None,
        sam_revision: str | None = None,
        local_files_only: bool = False,
        device: str | None = None,
        dtype: str = "float32",
        box_threshold: float = 0.35,
        mask_threshold: float = 0.0,
        redetect_every: int = 1,
        track_margin: float = 0.1,
        warn_interval_s: float = 30.0,
    ):
        super().__init__(warn_interval_s)
        if dtype not in _DTYPES:
            raise SegmenterConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        if not 0.0 <= box_threshold <= 1.0:
            raise SegmenterConfigError(f"box_threshold must be in [0, 1], got {box_threshold}")
        if isinstance(redetect_every, bool) or not isinstance(redetect_every, int) or redetect_every < 1:
            raise SegmenterConfigError(
                f"redetect_every must be a whole number of calls >= 1 (1: detect every call), got "
                f"{redetect_every!r}"
            )
        if not 0.0 <= track_margin <= 1.0:
            raise SegmenterConfigError(f"track_margin must be in [0, 1], got {track_margin}")
        self.redetect_every, self.track_margin = redetect_every, float(track_margin)
        self.detections = 0
        self._tracks: list[np.ndarray | None] | None = None  # each image's last mask box (xyxy)
        self._track_prompts: list[str] | None = None
        self._calls_since_detect = 0
        try:
            from transformers import (
                GroundingDinoForObjectDetection,
                GroundingDinoProcessor,
                Sam2Model,
                Sam2Processor,
            )
        except ImportError as error:
            raise SegmenterConfigError(
                "grounded_sam2 needs transformers>=5.4 and torchvision: pip install "
                "'lerobot_policy_attention_dp3[seg]'"
            ) from error
        self.detector = _resolve_model(detector, "detector", DEFAULT_DETECTOR)
        self.sam = _resolve_model(sam, "SAM 2 model", DEFAULT_SAM)
        self.detector_revision, self.sam_revision = detector_revision, sam_revision
        self.device = torch.device(
            device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu")
        )
        self.dtype = dtype
        self.box_threshold = float(box_threshold)
        self.mask_threshold = float(mask_threshold)

        detector_kwargs = {"revision": detector_revision, "local_files_only": local_files_only}
        sam_kwargs = {"revision": sam_revision, "local_files_only": local_files_only}
        self._detector_processor = _load_pretrained(
            GroundingDinoProcessor, self.detector, "detector", {"grounding-dino"}, **detector_kwargs
        )
        self._detector_model = _load_pretrained(
            GroundingDinoForObjectDetection, self.detector, "detector", {"grounding-dino"}, **detector_kwargs
        )
        self._sam_processor = _load_pretrained(
            Sam2Processor, self.sam, "SAM 2 model", {"sam2", "sam2_video"}, **sam_kwargs
        )
        self._sam_model = _load_pretrained(
            Sam2Model, self.sam, "SAM 2 model", {"sam2", "sam2_video"}, **sam_kwargs
        )
        self._detector_model.to(self.device).eval()
        self._sam_model.to(self.device).eval()
        self._max_text_len = int(self._detector_model.config.max_text_len)

    @property
    def config(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "detector": self.detector,
            "detector_revision": self.detector_revision,
            "sam": self.sam,
            "sam_revision": self.sam_revision,
            "dtype": self.dtype,
            "box_threshold": self.box_threshold,
            "mask_threshold": self.mask_threshold,
            "redetect_every": self.redetect_every,
            "track_margin": self.track_margin,
        }

    def reset(self) -> None:
        """Drop the tracks: the next call detects."""
        self._tracks, self._track_prompts, self._calls_since_detect = None, None, 0

    @staticmethod
    def _grounding_text(prompt: str) -> str:
        text = prompt.strip().lower()
        return text if text.endswith(".") else text + "."

    def _inputs_to(self, inputs) -> dict[str, torch.Tensor]:
        return {k: v.to(self.device) for k, v in inputs.items() if isinstance(v, torch.Tensor)}

    def _run(self, model, **inputs):
        """Forward pass without autograd, under autocast to ``dtype`` unless it is float32."""
        autocast = torch.autocast(self.device.type, _DTYPES[self.dtype], enabled=self.dtype != "float32")
        with torch.inference_mode(), autocast:
            return model(**inputs)

    def detect(self, frames: np.ndarray, prompts: list[str]) -> list[tuple[np.ndarray, float] | None]:
        """Best box per image: ``(xyxy pixels float32 (4,), score)`` or None when none passes the threshold.

        Args:
            frames: ``(B, H, W, 3)`` uint8 RGB.
            prompts: ``B`` prompts.
        """
        batch, height, width = frames.shape[:3]
        images = list(torch.from_numpy(frames).permute(0, 3, 1, 2))
        # Each text ends with "." so the processor keeps one prompt per image (a flat list of period-less
        # strings would be merged into one prompt as candidate labels of a single image).
        texts = [self._grounding_text(p) for p in prompts]
        inputs = self._detector_processor(
            images=images,
            text=texts,
            return_tensors="pt",
            padding="longest",
            truncation=True,
            max_length=self._max_text_len,
            device=self.device,
        )
        inputs = self._inputs_to(inputs)
        outputs = self._run(self._detector_model, **inputs)
        outputs.logits = outputs.logits.float()
        outputs.pred_boxes = outputs.pred_boxes.float()
        results = self._detector_processor.post_process_grounded_object_detection(
            outputs,
            input_ids=inputs["input_ids"],
            threshold=self.box_threshold,
            target_sizes=[(height, width)] * batch,
        )
        best: list[tuple[np.ndarray, float] | None] = []
        for prompt, result in zip(prompts, results, strict=True):
            scores = result["scores"]
            if not prompt.strip() or scores.numel() == 0:
                best.append(None)
                continue
            top = int(torch.argmax(scores))
            box = result["boxes"][top].cpu().numpy().astype(np.float32)
            box[[0, 2]] = box[[0, 2]].clip(0, width)
            box[[1, 3]] = box[[1, 3]].clip(0, height)
            if box[2] - box[0] < 1 or box[3] - box[1] < 1:
                best.append(None)
                continue
            best.append((box, float(scores[top])))
        return best

    def _segment(self, frames, prompts, given_masks):
        masks = np.zeros(frames.shape[:3], dtype=bool)
        due = (
            self._tracks is None or len(self._tracks) != len(frames) or self._track_prompts != prompts
            or self._calls_since_detect % self.redetect_every == 0
        )
        if due:
            self._calls_since_detect = 0
            to_detect = list(range(len(frames)))
        else:
            tracked = [i for i, box in enumerate(self._tracks) if box is not None]
            if tracked:
                height, width = frames.shape[1:3]
                boxes = [grow_box(self._tracks[i], self.track_margin, width, height) for i in tracked]
                masks[tracked] = self.segment_boxes(frames[tracked], boxes)
            to_detect = [i for i in range(len(frames)) if not masks[i].any()]  # no track, or lost it
        if to_detect:
            self.detections += len(to_detect)
            detections = self.detect(frames[to_detect], [prompts[i] for i in to_detect])
            found = [i for i, d in zip(to_detect, detections, strict=True) if d is not None]
            if found:
                boxes = [d[0] for d in detections if d is not None]
                masks[found] = self.segment_boxes(frames[found], boxes)
        if self.redetect_every > 1:
            self._tracks = [mask_box(mask) for mask in masks]
            self._track_prompts = list(prompts)
            self._calls_since_detect += 1
        return masks

    def segment_boxes(self, frames: np.ndarray, boxes: list[np.ndarray]) -> np.ndarray:
        """SAM 2 alone: ``(n, H, W, 3)`` uint8 RGB and one xyxy pixel box per image -> ``(n, H, W)`` bool
        masks (the second half of :meth:`segment`, e.g. prompted with a box from an earlier frame)."""
        masks = np.zeros(frames.shape[:3], dtype=bool)
        images = list(torch.from_numpy(frames).permute(0, 3, 1, 2))
        boxes = [[np.asarray(box, dtype=np.float32).tolist()] for box in boxes]
        inputs = self._sam_processor(
            images=images, input_boxes=boxes, return_tensors="pt", device=self.device
        )
        original_sizes = inputs["original_sizes"]
        inputs = self._inputs_to(inputs)
        outputs = self._run(
            self._sam_model,
            pixel_values=inputs["pixel_values"],
            input_boxes=inputs["input_boxes"],
            multimask_output=False,
        )
        # pred_masks: (n, boxes=1, masks=1, h, w) low-resolution logits -> (n, 1, 1, H, W) bool.
        full = self._sam_processor.post_process_masks(
            outputs.pred_masks.float(), original_sizes, mask_threshold=self.mask_threshold, binarize=True
        )
        for i, mask in enumerate(full):
            masks[i] = mask[0, 0].cpu().numpy()
        return masks


# ----------------------------------------------------------------------------------------------------
# Factory


SEGMENTERS: dict[str, type[Segmenter]] = {
    cls.kind: cls for cls in (GroundedSam2Segmenter, HsvSegmenter, GroundTruthSegmenter, NoneSegmenter)
}


def make_segmenter(kind: str, **kwargs: Any) -> Segmenter:
    """Build a segmenter by kind: ``grounded_sam2``, ``hsv``, ``ground_truth`` or ``none``.

    ``kwargs`` go to the class's constructor (:class:`GroundedSam2Segmenter`, :class:`HsvSegmenter`,
    :class:`GroundTruthSegmenter`, :class:`NoneSegmenter`).

    Raises:
        SegmenterConfigError: unknown kind, unknown keyword, or whatever the constructor rejects.
    """
    if kind not in SEGMENTERS:
        raise SegmenterConfigError(f"unknown segmenter {kind!r}; choose one of {sorted(SEGMENTERS)}")
    try:
        return SEGMENTERS[kind](**kwargs)
    except TypeError as error:
        raise SegmenterConfigError(f"bad options for the {kind!r} segmenter: {error}") from error
