"""The dataset annotation command on tiny RGB-D datasets: mask values, untouched source, other features
unchanged, resume after an interruption, and the tiny Grounding DINO + SAM 2 pair."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from lerobot_attention_dp3 import AttentionDP3Config
from lerobot_attention_dp3.keys import camera_keys
from lerobot_attention_dp3.perception.segmentation import HsvSegmenter
from lerobot_attention_dp3.tools import annotate
from lerobot_attention_dp3.tools.annotate import AnnotationError, annotate_dataset, main
from lerobot_attention_dp3.tools.synthetic import make_calibration
from tests.tiny_segmenters import save_tiny_grounded_sam2

H, W = 48, 64
EPISODES, FRAMES = 2, 3
RGB, DEPTH, MASK = "observation.images.front", "observation.images.front_depth", camera_keys("front").mask


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """The tiny models are far faster on one thread than on a contended pool (shared CI cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def square(episode: int, frame: int) -> tuple[slice, slice]:
    """Where the red square is in a frame of the synthetic dataset."""
    y, x = 8 + 4 * episode, 10 + 6 * frame
    return slice(y, y + 12), slice(x, x + 14)


def make_dataset(root: Path, use_videos: bool) -> None:
    """2 episodes x 3 frames: RGB with a red square on grey noise, uint16 depth, state, action."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import hw_to_dataset_features

    features = hw_to_dataset_features(
        {"front": (H, W, 3), "front_depth": (H, W, 1)}, "observation", use_videos
    )
    names = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
    features["observation.state"] = {"dtype": "float32", "shape": (6,), "names": names}
    features["action"] = {"dtype": "float32", "shape": (6,), "names": names}
    dataset = LeRobotDataset.create("local/src", fps=10, features=features, root=root, use_videos=use_videos)
    rng = np.random.default_rng(0)
    for episode in range(EPISODES):
        for frame in range(FRAMES):
            rgb = np.repeat(rng.integers(60, 180, (H, W, 1), dtype=np.uint8), 3, axis=2)
            rgb[square(episode, frame)] = (230, 20, 20)
            dataset.add_frame(
                {
                    RGB: rgb,
                    DEPTH: rng.integers(300, 4000, (H, W, 1), dtype=np.uint16),
                    "observation.state": rng.normal(size=6).astype(np.float32),
                    "action": rng.normal(size=6).astype(np.float32),
                    "task": f"put the red cube in the bowl {episode}",
                }
            )
        dataset.save_episode()
    dataset.finalize()


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in root.rglob("*")
        if p.is_file()
    }


def data_table(root: Path):
    (path,) = (root / "data").glob("*/*.parquet")
    return pq.read_table(path)


def stored_masks(root: Path) -> list[np.ndarray]:
    """The mask column decoded straight from the parquet PNG bytes, as (H, W, 3) uint8."""
    column = data_table(root).column(MASK).to_pylist()
    return [cv2.imdecode(np.frombuffer(v["bytes"], np.uint8), cv2.IMREAD_UNCHANGED) for v in column]


def episode_and_frame(root: Path) -> list[tuple[int, int]]:
    table = data_table(root)
    episodes, frames = table.column("episode_index").to_pylist(), table.column("frame_index").to_pylist()
    return list(zip(episodes, frames, strict=True))


@pytest.fixture(scope="module")
def image_source(tmp_path_factory):
    root = tmp_path_factory.mktemp("image_source") / "src"
    make_dataset(root, use_videos=False)
    return root


def test_annotate_hsv_writes_mask_feature_and_keeps_everything_else(image_source, tmp_path):
    before = tree_digest(image_source)
    out = tmp_path / "dst"
    main(
        [
            "--repo-id",
            "local/src",
            "--root",
            str(image_source),
            "--output-root",
            str(out),
            "--output-repo-id",
            "local/dst",
            "--segmenter",
            "hsv",
            "--morph-kernel",
            "0",
            "--batch-size",
            "2",
        ]
    )
    assert tree_digest(image_source) == before
    assert not out.with_name("dst.partial").exists()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    source, result = LeRobotDataset("local/src", root=image_source), LeRobotDataset("local/dst", root=out)
    info, source_info = (
        json.loads((root / "meta" / "info.json").read_text()) for root in (out, image_source)
    )
    mask_feature = info["features"].pop(MASK)
    assert mask_feature.pop("info")["mask_provenance"]["segmenter"]["morph_kernel"] == 0  # checked below
    assert mask_feature == {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channels"]}
    assert info == source_info
    assert result.meta.depth_keys == [DEPTH]
    assert result.meta.total_episodes == EPISODES and result.meta.total_frames == EPISODES * FRAMES
    assert result.meta.tasks.equals(source.meta.tasks)

    # Stored masks: three equal uint8 channels, 255 exactly on the square.
    for image, (episode, frame) in zip(stored_masks(out), episode_and_frame(out), strict=True):
        assert image.shape == (H, W, 3) and image.dtype == np.uint8
        assert (image[..., 0] == image[..., 1]).all() and (image[..., 0] == image[..., 2]).all()
        expected = np.zeros((H, W), np.uint8)
        expected[square(episode, frame)] = 255
        np.testing.assert_array_equal(image[..., 0], expected)

    # All other columns, depth image bytes included, are copied as stored.
    source_table, table = data_table(image_source), data_table(out)
    assert table.column_names == [*source_table.column_names, MASK]
    for column in source_table.column_names:
        assert source_table.column(column).equals(table.column(column)), column
    for i in range(len(result)):
        a, b = source[i], result[i]
        assert a.keys() | {MASK} == b.keys()
        for key in a:
            if key != "task":
                assert (a[key] == b[key]).all(), key
        assert b[MASK].shape == (3, H, W) and set(b[MASK].unique().tolist()) == {0.0, 1.0}

    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats[MASK]["mean"] == [[[12 * 14 / (H * W)]]] * 3 and stats[MASK]["count"] == [EPISODES * FRAMES]
    assert {k: v for k, v in stats.items() if k != MASK} == json.loads(
        (image_source / "meta" / "stats.json").read_text()
    )
    episodes = pq.read_table(sorted((out / "meta" / "episodes").glob("*/*.parquet"))[0])
    assert episodes.column(f"stats/{MASK}/max").to_pylist() == [[[[1.0]]] * 3] * EPISODES
    provenance = json.loads((out / "meta" / "mask_annotation.json").read_text())
    assert provenance["segmenter"]["kind"] == "hsv" and provenance["empty_frames"] == 0
    # The mask feature carries the same record, which a policy config built from the dataset keeps.
    features = json.loads((out / "meta" / "info.json").read_text())["features"]
    record = features[MASK]["info"]["mask_provenance"]
    assert record == {"segmenter": provenance["segmenter"], "prompt": None, "camera": "front"}
    cfg = AttentionDP3Config(calibration=make_calibration(W, H).to_dict())
    cfg.set_dataset_feature_metadata(features)
    assert cfg.mask_provenance == record


def test_annotate_resumes_after_an_interruption(image_source, tmp_path, monkeypatch):
    out = tmp_path / "dst"
    real = HsvSegmenter.segment_frame

    def failing_after(frames: int, error: BaseException):
        calls = {"n": 0}

        def segment_frame(self, frame):
            calls["n"] += 1
            if calls["n"] > frames:
                raise error
            return real(self, frame)

        return segment_frame

    # Ctrl-C in the middle of episode 1: episode 0 is kept, nothing appears under the final name.
    monkeypatch.setattr(HsvSegmenter, "segment_frame", failing_after(FRAMES + 1, KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        annotate_dataset("local/src", image_source, out, HsvSegmenter("red", morph_kernel=0), batch_size=1)
    assert not out.exists()
    assert sorted(p.name for p in (out.with_name("dst.partial") / "masks").iterdir()) == [
        "episode_000000.npz"
    ]

    # A segmentation error stops the run instead of writing empty masks.
    monkeypatch.setattr(HsvSegmenter, "segment_frame", failing_after(0, RuntimeError("camera cable pulled")))
    with pytest.raises(
        AnnotationError, match=r"segmentation failed in episode 1 .RuntimeError: camera cable pulled."
    ):
        annotate_dataset("local/src", image_source, out, HsvSegmenter("red", morph_kernel=0))
    assert not out.exists()

    with pytest.raises(AnnotationError, match="other settings"):
        annotate_dataset("local/src", image_source, out, HsvSegmenter("green", morph_kernel=0))

    monkeypatch.setattr(HsvSegmenter, "segment_frame", real)
    summary = annotate_dataset("local/src", image_source, out, HsvSegmenter("red", morph_kernel=0))
    assert (summary.resumed_episodes, summary.frames, summary.empty_frames) == (1, EPISODES * FRAMES, 0)
    fresh = tmp_path / "fresh"
    annotate_dataset("local/src", image_source, fresh, HsvSegmenter("red", morph_kernel=0))
    for a, b in zip(stored_masks(out), stored_masks(fresh), strict=True):
        np.testing.assert_array_equal(a, b)

    with pytest.raises(AnnotationError, match="already exists"):
        annotate_dataset("local/src", image_source, out, HsvSegmenter("red"))
    with pytest.raises(AnnotationError, match="no RGB camera 'wrist'"):
        annotate_dataset("local/src", image_source, tmp_path / "x", HsvSegmenter("red"), camera="wrist")


def test_annotate_video_dataset_copies_videos_bytewise(tmp_path):
    source = tmp_path / "src"
    make_dataset(source, use_videos=True)
    summary = annotate_dataset("local/src", source, tmp_path / "dst", HsvSegmenter("red"), batch_size=4)
    assert summary.empty_frames == 0
    videos = {k: v for k, v in tree_digest(source).items() if k.startswith("videos/")}
    assert len(videos) == 2 and videos.items() <= tree_digest(tmp_path / "dst").items()
    out = tmp_path / "dst"
    for image, (episode, frame) in zip(stored_masks(out), episode_and_frame(out), strict=True):
        ys, xs = square(episode, frame)
        assert (
            image[ys.start + 2 : ys.stop - 2, xs.start + 2 : xs.stop - 2].min() == 255
        )  # lossy RGB: inner part
        assert image[..., 0].astype(bool).sum() < 1.5 * 12 * 14


def test_annotate_with_tiny_grounded_sam2(image_source, tmp_path, capsys):
    detector, sam = save_tiny_grounded_sam2(tmp_path / "models")
    out = tmp_path / "dst"
    main(
        [
            "--repo-id",
            "local/src",
            "--root",
            str(image_source),
            "--output-root",
            str(out),
            "--segmenter",
            "grounded_sam2",
            "--detector",
            str(detector),
            "--sam",
            str(sam),
            "--local-files-only",
            "--device",
            "cpu",
            "--box-threshold",
            "0",
            "--prompt",
            "red cube",
        ]
    )
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == EPISODES * FRAMES and summary["mask_key"] == MASK
    images = stored_masks(out)
    assert len(images) == EPISODES * FRAMES
    for image in images:
        assert image.shape == (H, W, 3) and set(np.unique(image)) <= {0, 255}
        assert (image[..., 0] == image[..., 2]).all()
    provenance = json.loads((out / "meta" / "mask_annotation.json").read_text())
    assert provenance["prompt"] == "red cube"
    assert (
        provenance["segmenter"]["detector"] == str(detector)
        and provenance["segmenter"]["box_threshold"] == 0.0
    )
    assert (
        annotate.build_parser().parse_args(["--repo-id", "a", "--root", "b", "--output-root", "c"]).segmenter
        == "grounded_sam2"
    )


def test_cli_reports_configuration_errors_without_traceback(image_source, tmp_path, capsys):
    missing = tmp_path / "models" / "gdino"
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "--repo-id",
                "local/src",
                "--root",
                str(image_source),
                "--output-root",
                str(tmp_path / "dst"),
                "--detector",
                str(missing),
                "--sam",
                str(tmp_path),
                "--local-files-only",
            ]
        )
    assert exit_info.value.code == 2
    assert f"detector folder {missing} does not exist" in capsys.readouterr().err
    assert not (tmp_path / "dst").exists() and not (tmp_path / "dst.partial").exists()
