"""Segmenters: HSV values on synthetic images, the mask contract, failure handling, and the Grounding DINO +
SAM 2 plumbing with tiny random models built offline and loaded from local folders."""

import logging

import cv2
import numpy as np
import pytest
import torch

from lerobot_attention_dp3.perception.geometry import grow_box, mask_box
from lerobot_attention_dp3.perception.segmentation import (
    GroundedSam2Segmenter,
    GroundTruthSegmenter,
    HsvSegmenter,
    NoneSegmenter,
    SegmentationError,
    SegmenterConfigError,
    as_bool_masks,
    make_segmenter,
    masks_to_dataset_images,
)
from tests.tiny_segmenters import save_tiny_grounded_sam2

H, W = 480, 640


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """The tiny models are far faster on one thread than on a contended pool (shared CI cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def hsv_colour(hue_deg: float, sat: float = 1.0, val: float = 1.0) -> tuple[int, int, int]:
    """RGB uint8 of an HSV colour (hue in degrees)."""
    pixel = np.array([[[hue_deg / 2.0, sat * 255, val * 255]]], np.float32).astype(np.uint8)
    return tuple(int(c) for c in cv2.cvtColor(pixel, cv2.COLOR_HSV2RGB)[0, 0])


def grey_noise(seed: int = 0) -> np.ndarray:
    """An unsaturated noisy background (no hue passes the presets' saturation floor)."""
    rng = np.random.default_rng(seed)
    return np.repeat(rng.integers(40, 200, (H, W, 1), dtype=np.uint8), 3, axis=2)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    return save_tiny_grounded_sam2(tmp_path_factory.mktemp("tiny_models"))


@pytest.fixture(scope="module")
def gsam(tiny_models):
    detector, sam = tiny_models
    return make_segmenter(
        "grounded_sam2",
        detector=str(detector),
        sam=str(sam),
        local_files_only=True,
        device="cpu",
        box_threshold=0.0,
    )


# ---------------------------------------------------------------------------------------------- HSV


def test_hsv_square_iou():
    image = grey_noise()
    image[100:220, 300:420] = (220, 20, 30)
    truth = np.zeros((H, W), bool)
    truth[100:220, 300:420] = True

    exact = HsvSegmenter("red", morph_kernel=0).segment(image[None], ["red cube"])
    assert exact.shape == (1, H, W) and exact.dtype == np.bool_
    assert iou(exact[0], truth) == 1.0
    cleaned = HsvSegmenter("red").segment(image[None], ["red cube"])
    assert iou(cleaned[0], truth) > 0.99


def test_hsv_red_wraps_around_hue_zero():
    image = grey_noise()
    squares = {350: (50, 50), 0: (50, 200), 10: (50, 350), 120: (250, 50), 300: (250, 200), 30: (250, 350)}
    for hue, (y, x) in squares.items():
        image[y : y + 60, x : x + 60] = hsv_colour(hue)

    def found(segmenter):
        mask = segmenter.segment(image[None], ["x"])[0]
        return {hue for hue, (y, x) in squares.items() if mask[y : y + 60, x : x + 60].all()}

    options = {"largest_component": False, "morph_kernel": 0}
    assert found(HsvSegmenter("red", **options)) == {350, 0, 10}
    assert found(HsvSegmenter(None, hue=(0, 20), saturation=(0.5, 1), value=(0.2, 1), **options)) == {0, 10}
    assert found(HsvSegmenter("green", **options)) == {120}
    assert HsvSegmenter("red", **options).segment(image[None], ["x"])[0].sum() == 3 * 60 * 60


def test_hsv_largest_component_and_min_area():
    image = grey_noise()
    image[10:30, 10:30] = (255, 0, 0)
    image[200:260, 300:360] = (255, 0, 0)
    mask = HsvSegmenter("red", morph_kernel=0).segment(image[None], ["x"])[0]
    assert mask.sum() == 60 * 60 and mask[200:260, 300:360].all()
    everything = HsvSegmenter("red", morph_kernel=0, largest_component=False).segment(image[None], ["x"])[0]
    assert everything.sum() == 60 * 60 + 20 * 20
    too_small = HsvSegmenter("red", morph_kernel=0, min_area=60 * 60 + 1)
    assert not too_small.segment(image[None], ["x"]).any() and too_small.failures == 1


def test_torch_float_batch_matches_numpy_batch():
    images = np.stack([grey_noise(1), grey_noise(2)])
    images[0, 50:100, 50:150] = (200, 10, 10)
    images[1, 300:400, 400:500] = (250, 30, 60)
    tensor = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    segmenter = HsvSegmenter("red")
    from_numpy = segmenter.segment(images, ["red cube", "red cube"])
    from_torch = segmenter.segment(tensor, ["red cube"])
    assert from_torch.shape == (2, H, W)
    np.testing.assert_array_equal(from_numpy, from_torch)
    assert from_numpy[0, 60:90, 60:140].all() and not from_numpy[0, 300:400, 400:500].any()
    assert from_numpy[1, 310:390, 410:490].all() and not from_numpy[1, 50:100, 50:150].any()


def test_nothing_found_is_counted_and_warned_once(caplog):
    segmenter = HsvSegmenter("red", warn_interval_s=60.0)
    blank = grey_noise()[None]
    with caplog.at_level(logging.WARNING, logger="lerobot_attention_dp3.perception.segmentation"):
        first = segmenter.segment(blank, ["red cube"])
        second = segmenter.segment(np.concatenate([blank, blank]), ["red cube"])
    assert not first.any() and not second.any() and second.shape == (2, H, W)
    assert (segmenter.images, segmenter.failures, segmenter.errors) == (3, 3, 0)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "found nothing" in warnings[0].getMessage()


def test_input_contract_violations_raise():
    segmenter = HsvSegmenter("red")
    with pytest.raises(ValueError, match="uint8"):
        segmenter.segment(np.zeros((1, H, W, 3), np.float32), ["x"])
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        segmenter.segment(np.zeros((H, W, 3), np.uint8), ["x"])
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        segmenter.segment(torch.zeros(1, H, W, 3), ["x"])
    with pytest.raises(ValueError, match="2 prompts for 3 images"):
        segmenter.segment(np.zeros((3, H, W, 3), np.uint8), ["a", "b"])
    with pytest.raises(ValueError, match="sequence of strings"):
        segmenter.segment(np.zeros((1, H, W, 3), np.uint8), "red cube")


def test_ground_truth_passthrough_and_missing_mask():
    truth = np.zeros((2, H, W), bool)
    truth[0, 10:50, 20:80] = True
    truth[1, 100:300, 200:220] = True
    stored = masks_to_dataset_images(truth)
    assert stored.shape == (2, H, W, 3) and stored.dtype == np.uint8
    assert set(np.unique(stored)) == {0, 255} and (stored[..., 0] == stored[..., 2]).all()
    batch_form = torch.from_numpy(stored).permute(0, 3, 1, 2).float() / 255.0

    segmenter = GroundTruthSegmenter()
    images = np.zeros((2, H, W, 3), np.uint8)
    for given in (truth, stored, batch_form, torch.from_numpy(truth)):
        np.testing.assert_array_equal(segmenter.segment(images, ["x"], given_masks=given), truth)
    assert segmenter.failures == 0

    # A missing or mis-shaped mask is an error, never an empty mask.
    with pytest.raises(SegmentationError, match="no mask in the observation"):
        segmenter.segment(images, ["x"])
    with pytest.raises(SegmentationError, match=r"given masks are \(2, 100, 640\)"):
        segmenter.segment(images, ["x"], given_masks=truth[:, :100])
    assert (segmenter.failures, segmenter.errors) == (0, 4)
    empty = segmenter.segment(images, ["x"], given_masks=np.zeros_like(truth))
    assert not empty.any() and (segmenter.failures, segmenter.errors) == (2, 4)
    np.testing.assert_array_equal(as_bool_masks(batch_form[:, :1]), truth)


def test_none_segmenter_is_empty_without_failures():
    segmenter = NoneSegmenter()
    masks = segmenter.segment(torch.rand(3, 3, 24, 32), ["x"])
    assert masks.shape == (3, 24, 32) and masks.dtype == np.bool_ and not masks.any()
    assert segmenter.failures == 0 and segmenter.images == 3


def test_factory_kinds_and_errors():
    assert isinstance(make_segmenter("hsv", color="blue"), HsvSegmenter)
    assert isinstance(make_segmenter("ground_truth"), GroundTruthSegmenter)
    assert isinstance(make_segmenter("none"), NoneSegmenter)
    with pytest.raises(SegmenterConfigError, match="unknown segmenter 'sam3'"):
        make_segmenter("sam3")
    with pytest.raises(SegmenterConfigError, match="bad options for the 'hsv' segmenter"):
        make_segmenter("hsv", colour="red")
    with pytest.raises(SegmenterConfigError, match="unknown HSV colour 'teal'"):
        make_segmenter("hsv", color="teal")
    with pytest.raises(SegmenterConfigError, match="saturation range"):
        make_segmenter("hsv", saturation=(0.8, 0.2))


# ----------------------------------------------------------------------------- Grounding DINO + SAM 2


def test_grounded_sam2_shapes_and_batching(gsam):
    assert isinstance(gsam, GroundedSam2Segmenter) and gsam.device.type == "cpu"
    rng = np.random.default_rng(0)
    height, width = 240, 320
    images = rng.integers(0, 256, (2, height, width, 3), dtype=np.uint8)

    masks = gsam.segment(images, ["red cube", "pick up the green block"])
    assert masks.shape == (2, height, width) and masks.dtype == np.bool_
    assert masks.any(axis=(1, 2)).all() and gsam.failures == 0

    boxes = gsam.detect(images, ["red cube", "red cube"])
    for box, score in boxes:
        assert box.shape == (4,) and 0.0 <= score <= 1.0
        assert 0 <= box[0] < box[2] <= width and 0 <= box[1] < box[3] <= height
    single_box, _ = gsam.detect(images[1:], ["red cube"])[0]
    np.testing.assert_allclose(single_box, boxes[1][0], atol=0.5)

    batched = gsam.segment(images, ["red cube"])
    single = gsam.segment(images[1:], ["red cube"])
    assert (batched[1] == single[0]).mean() > 0.99
    from_torch = gsam.segment(torch.from_numpy(images).permute(0, 3, 1, 2) / 255.0, ["red cube"])
    assert (from_torch == batched).mean() > 0.99


def test_grounded_sam2_nothing_detected_counts_failures(tiny_models):
    detector, sam = tiny_models
    segmenter = GroundedSam2Segmenter(
        str(detector), str(sam), local_files_only=True, device="cpu", box_threshold=1.0
    )
    masks = segmenter.segment(np.zeros((2, 120, 160, 3), np.uint8), ["red cube", "blue block"])
    assert masks.shape == (2, 120, 160) and not masks.any()
    assert (segmenter.failures, segmenter.errors) == (2, 0)
    assert segmenter.detect(np.zeros((1, 120, 160, 3), np.uint8), ["red cube"]) == [None]


def test_grounded_sam2_exception_raises_instead_of_empty_masks(gsam, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("CUDA out of memory (simulated)")

    monkeypatch.setattr(gsam._sam_model, "forward", broken)
    failures, errors = gsam.failures, gsam.errors
    with pytest.raises(SegmentationError, match="CUDA out of memory") as raised:
        gsam.segment(np.full((2, 64, 80, 3), 128, np.uint8), ["red cube"])
    assert isinstance(raised.value.__cause__, RuntimeError)
    assert (gsam.failures - failures, gsam.errors - errors) == (0, 2)
    assert gsam.last_error == "RuntimeError: CUDA out of memory (simulated)"


def test_grounded_sam2_configuration_errors(tiny_models, tmp_path):
    detector, sam = tiny_models
    missing = tmp_path / "no_such_model"
    with pytest.raises(SegmenterConfigError, match=f"detector folder {missing} does not exist"):
        GroundedSam2Segmenter(str(missing), str(sam), local_files_only=True)
    with pytest.raises(SegmenterConfigError, match=r"no config.json"):
        GroundedSam2Segmenter(str(tmp_path), str(sam), local_files_only=True)
    with pytest.raises(SegmenterConfigError, match="is a 'sam2' model, expected grounding-dino"):
        GroundedSam2Segmenter(str(sam), str(sam), local_files_only=True)
    with pytest.raises(SegmenterConfigError, match="cannot load the SAM 2 model 'no-such-org/no-such-sam'"):
        GroundedSam2Segmenter(str(detector), "no-such-org/no-such-sam", local_files_only=True)


@pytest.mark.parametrize("dtype", ["bfloat16", "float16"])
def test_grounded_sam2_autocast_dtype(tiny_models, dtype):
    detector, sam = tiny_models
    segmenter = GroundedSam2Segmenter(
        str(detector), str(sam), local_files_only=True, device="cpu", dtype=dtype, box_threshold=0.0
    )
    masks = segmenter.segment(np.random.default_rng(0).integers(0, 256, (2, 96, 128, 3), np.uint8), ["cube"])
    assert masks.shape == (2, 96, 128) and segmenter.errors == 0, segmenter.last_error
    with pytest.raises(SegmenterConfigError, match="dtype must be one of"):
        GroundedSam2Segmenter(str(detector), str(sam), local_files_only=True, dtype="int8")


def test_mask_box_and_grow_box_by_hand():
    mask = np.zeros((10, 20), bool)
    mask[2:5, 3:9] = True  # rows 2-4, columns 3-8
    np.testing.assert_array_equal(mask_box(mask), [3, 2, 9, 5])
    assert mask_box(np.zeros((4, 4), bool)) is None
    # 6 x 3 box grown by 0.5 of its size: 3 and 1.5 pixels on each side, clipped to the 20 x 10 image.
    np.testing.assert_allclose(grow_box(np.array([3, 2, 9, 5]), 0.5, 20, 10), [0, 0.5, 12, 6.5])


def test_tracking_detects_every_nth_call_and_again_when_the_track_is_lost(tiny_models, monkeypatch):
    """With redetect_every=3 the detector runs on calls 0, 3, 6; between, SAM 2 is prompted with each
    image's last mask box grown by track_margin; an image whose tracked mask is empty is detected again
    in the same call, and reset() starts over."""
    detector, sam = tiny_models
    segmenter = GroundedSam2Segmenter(str(detector), str(sam), local_files_only=True, device="cpu",
                                      box_threshold=0.0, redetect_every=3, track_margin=0.5)
    assert segmenter.config["redetect_every"] == 3 and segmenter.config["track_margin"] == 0.5
    height, width = 40, 60
    detected, prompted = [], []
    lose = set()  # (call, image) pairs whose tracked mask comes back empty

    def detect(frames, prompts):
        detected.append((calls[0], len(frames)))
        return [(np.array([10, 10, 20, 16], np.float32), 0.9) for _ in frames]

    def segment_boxes(frames, boxes):
        prompted.append((calls[0], [b.tolist() for b in boxes]))
        masks = np.zeros((len(frames), height, width), bool)
        for i, (x0, y0, x1, y1) in enumerate(boxes):
            masks[i, int(y0) + 1 : int(y1) - 1, int(x0) + 1 : int(x1) - 1] = True  # 1 px inside the box
        for call, image in lose:
            if call == calls[0] and len(frames) == 2:
                masks[image] = False
        return masks

    monkeypatch.setattr(segmenter, "detect", detect)
    monkeypatch.setattr(segmenter, "segment_boxes", segment_boxes)
    frames = np.zeros((2, height, width, 3), np.uint8)
    calls = [0]
    for call in range(7):
        calls[0] = call
        if call == 4:
            lose.add((4, 1))  # image 1 loses its track on call 4
        masks = segmenter.segment(frames, ["red cube"])
        assert masks.any(axis=(1, 2)).all()
    assert detected == [(0, 2), (3, 2), (4, 1), (6, 2)]
    assert segmenter.detections == 2 + 2 + 1 + 2
    # Call 1 tracks the mask of call 0: box 11..19 x 11..15 grown by half its size (4 and 2 px a side).
    assert prompted[1] == (1, [[7.0, 9.0, 23.0, 17.0]] * 2)
    segmenter.reset()
    calls[0] = 7
    segmenter.segment(frames, ["red cube"])
    assert detected[-1] == (7, 2)  # a new episode detects again
    segmenter.segment(frames[:1], ["red cube"])
    assert detected[-1] == (7, 1)  # so does a new batch size
    with pytest.raises(SegmenterConfigError, match="redetect_every must be a whole number"):
        GroundedSam2Segmenter(str(detector), str(sam), local_files_only=True, redetect_every=0)
