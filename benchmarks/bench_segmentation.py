"""Per-call segmentation latency: HSV, the tiny random Grounding DINO + SAM 2 pair, and real models.

::

    python benchmarks/bench_segmentation.py                      # HSV + tiny models, CPU, 640x480
    python benchmarks/bench_segmentation.py --real-size          # + the real models' size, random weights
    python benchmarks/bench_segmentation.py --real-size --device cuda --dtype bfloat16   # the same on a GPU
    python benchmarks/bench_segmentation.py --device cuda \\
        --detector IDEA-Research/grounding-dino-tiny --sam facebook/sam2.1-hiera-tiny --local-files-only

Prints, per segmenter, the median and 90th percentile of the wall time of ``segment()`` (and of the
Grounding DINO ``detect()`` part) over ``--calls`` calls after ``--warmup`` calls, in milliseconds per
call of ``--batch`` images. The tiny models measure the plumbing (pre/post-processing, resizing masks to
full resolution), not the real models' cost. ``--real-size`` builds grounding-dino-tiny (Swin-T, BERT-base,
900 queries, images resized to 800 px on the short side) and sam2.1-hiera-tiny (Hiera-T at 1024x1024)
from their published configurations with random weights: no download, the same compute (the random
detector may find nothing, so SAM 2 is timed on its own too, prompted with a fixed box).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lerobot_attention_dp3.perception.segmentation import GroundedSam2Segmenter, HsvSegmenter

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.tiny_segmenters import save_tiny_grounded_sam2  # the tests' tiny models


def frames(batch: int, height: int, width: int) -> np.ndarray:
    """``(batch, height, width, 3)`` uint8: grey noise with a red square (about 3% of the image)."""
    rng = np.random.default_rng(0)
    images = np.repeat(rng.integers(40, 200, (batch, height, width, 1), dtype=np.uint8), 3, axis=3)
    side = max(height, width) // 8
    images[:, height // 2 : height // 2 + side, width // 2 : width // 2 + side] = (220, 20, 30)
    return images


def timed(fn, calls: int, warmup: int) -> tuple[float, float]:
    """Median and 90th percentile wall time of ``fn()`` in milliseconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 90))


def report(name: str, device: str, images: np.ndarray, fn, calls: int, warmup: int) -> None:
    median, p90 = timed(fn, calls, warmup)
    batch, height, width = images.shape[:3]
    print(
        f"{name:<28} {device:<8} batch {batch}  {width}x{height}  median {median:8.1f} ms  p90 {p90:8.1f} ms"
    )


def save_real_size_grounded_sam2(folder: str | Path) -> tuple[Path, Path]:
    """Grounding DINO tiny and SAM 2.1 hiera-tiny, random weights, saved with processors into ``folder``.

    transformers' default ``GroundingDinoConfig`` is IDEA-Research/grounding-dino-tiny's architecture
    (Swin-T backbone, BERT-base text encoder, 6+6 layers, 900 queries) and its default ``Sam2Config``
    is facebook/sam2.1-hiera-tiny's (Hiera blocks 1-2-7-2 from width 96, 1024x1024 input). The BERT
    tokenizer gets a vocabulary of BERT-base's 30522 entries with the prompt's words in it.
    """
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        Sam2Config,
        Sam2ImageProcessor,
        Sam2Model,
        Sam2Processor,
    )

    folder = Path(folder)
    detector_dir, sam_dir = folder / "grounding_dino_tiny", folder / "sam2.1_hiera_tiny"
    torch.manual_seed(0)
    config = GroundingDinoConfig()
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "red", "cube", "pick", "up", "the", "."]
    vocab = words + [f"[unused{i}]" for i in range(config.text_config.vocab_size - len(words))]
    tokenizer = BertTokenizer(vocab={token: i for i, token in enumerate(vocab)})
    GroundingDinoForObjectDetection(config).save_pretrained(detector_dir)
    processor = GroundingDinoProcessor(image_processor=GroundingDinoImageProcessor(), tokenizer=tokenizer)
    processor.save_pretrained(detector_dir)
    Sam2Model(Sam2Config()).save_pretrained(sam_dir)
    Sam2Processor(image_processor=Sam2ImageProcessor()).save_pretrained(sam_dir)
    return detector_dir, sam_dir


def bench_grounded_sam2(name: str, segmenter: GroundedSam2Segmenter, images: np.ndarray, args) -> None:
    prompts = [args.prompt]
    device = str(segmenter.device)
    report(name, device, images, lambda: segmenter.segment(images, prompts), args.calls, args.warmup)
    report(
        "  detect only",
        device,
        images,
        lambda: segmenter.detect(images, prompts * len(images)),
        args.calls,
        args.warmup,
    )
    if segmenter.failures:
        print(f"  ({segmenter.failures} of {segmenter.images} images found nothing: masks were empty)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=20, help="timed calls per segmenter (default 20)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls first (default 3)")
    parser.add_argument("--batch", type=int, default=1, help="images per call (default 1)")
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--prompt", default="red cube")
    parser.add_argument("--real-size", action="store_true",
                        help="also time grounding-dino-tiny and sam2.1-hiera-tiny built with random weights")
    parser.add_argument("--detector", default=None, help="real Grounding DINO folder or Hub id")
    parser.add_argument("--sam", default=None, help="real SAM 2 folder or Hub id")
    parser.add_argument("--local-files-only", action="store_true")
    parser.add_argument("--device", default="cpu",
                        help="device of the real-size and real models (the tiny ones run on CPU)")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"],
                        help="autocast precision of the real-size and real models")
    parser.add_argument("--box-threshold", type=float, default=0.35, help="real models' box threshold")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads"
        + (f", {torch.cuda.get_device_name()}" if torch.cuda.is_available() else "")
    )

    images = frames(args.batch, args.height, args.width)
    hsv = HsvSegmenter("red")
    report("hsv", "cpu", images, lambda: hsv.segment(images, [args.prompt]), args.calls, args.warmup)

    with tempfile.TemporaryDirectory() as folder:
        detector, sam = save_tiny_grounded_sam2(folder)
        tiny = GroundedSam2Segmenter(
            str(detector), str(sam), local_files_only=True, device="cpu", box_threshold=0.0
        )
        bench_grounded_sam2("grounded_sam2 (tiny random)", tiny, images, args)

    if args.real_size:
        with tempfile.TemporaryDirectory() as folder:
            detector, sam = save_real_size_grounded_sam2(folder)
            real = GroundedSam2Segmenter(str(detector), str(sam), local_files_only=True, device=args.device,
                                         dtype=args.dtype, box_threshold=0.0)
            bench_grounded_sam2(f"grounded_sam2 (real size, random, {args.dtype})", real, images, args)
            height, width = images.shape[1:3]
            side = width / 8  # the test frames' red square
            boxes = [np.array([width / 2, height / 2, width / 2 + side, height / 2 + side])] * len(images)
            report("  SAM 2 only, one box", str(real.device), images,
                   lambda: real.segment_boxes(images, boxes), args.calls, args.warmup)

    if args.detector and args.sam:
        real = GroundedSam2Segmenter(
            args.detector,
            args.sam,
            local_files_only=args.local_files_only,
            device=args.device,
            dtype=args.dtype,
            box_threshold=args.box_threshold,
        )
        bench_grounded_sam2(f"grounded_sam2 ({args.dtype})", real, images, args)


if __name__ == "__main__":
    main()
