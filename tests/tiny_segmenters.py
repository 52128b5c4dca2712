"""Tiny randomly initialised Grounding DINO and SAM 2 models, built offline, for the segmentation tests
(and ``benchmarks/bench_segmentation.py``'s plumbing figures)."""

from pathlib import Path

import torch


def save_tiny_grounded_sam2(folder: str | Path) -> tuple[Path, Path]:
    """Write randomly initialised tiny Grounding DINO and SAM 2 models (with processors) for offline tests.

    They exercise the loading, batching and post-processing plumbing (about 0.4 M and 0.5 M
    parameters, milliseconds per call on CPU); their masks are meaningless.

    Returns:
        ``(detector_folder, sam_folder)``: ``folder/grounding_dino`` and ``folder/sam2``.
    """
    from transformers import (
        BertConfig,
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        Sam2Config,
        Sam2HieraDetConfig,
        Sam2ImageProcessor,
        Sam2MaskDecoderConfig,
        Sam2Model,
        Sam2Processor,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
        SwinConfig,
    )

    folder = Path(folder)
    detector_dir, sam_dir = folder / "grounding_dino", folder / "sam2"
    torch.manual_seed(0)

    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    words = ["red", "green", "blue", "cube", "block", "the", "pick", "up", "place", "."]
    tokens = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", *words, *letters, *(f"##{c}" for c in letters)]
    tokenizer = BertTokenizer(vocab={token: i for i, token in enumerate(tokens)})
    text_config = BertConfig(
        vocab_size=len(tokens),
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        max_position_embeddings=64,
    )
    backbone = SwinConfig(
        embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=7, out_indices=[2, 3, 4]
    )
    detector_config = GroundingDinoConfig(
        backbone_config=backbone,
        text_config=text_config,
        d_model=32,
        num_queries=20,
        max_text_len=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
    )
    GroundingDinoForObjectDetection(detector_config).save_pretrained(detector_dir)
    GroundingDinoProcessor(
        image_processor=GroundingDinoImageProcessor(size={"shortest_edge": 128, "longest_edge": 224}),
        tokenizer=tokenizer,
    ).save_pretrained(detector_dir)

    hiera = Sam2HieraDetConfig(
        hidden_size=12, image_size=128, blocks_per_stage=[1, 2, 7, 2], embed_dim_per_stage=[12, 24, 48, 96]
    )
    sam_config = Sam2Config(
        vision_config=Sam2VisionConfig(
            backbone_config=hiera,
            backbone_channel_list=[96, 48, 24, 12],
            backbone_feature_sizes=[[32, 32], [16, 16], [8, 8]],
            fpn_hidden_size=32,
        ),
        prompt_encoder_config=Sam2PromptEncoderConfig(
            hidden_size=32, image_size=128, patch_size=16, mask_input_channels=8
        ),
        mask_decoder_config=Sam2MaskDecoderConfig(
            hidden_size=32, hidden_act="relu", mlp_dim=64, num_attention_heads=4, iou_head_hidden_dim=32
        ),
    )
    Sam2Model(sam_config).save_pretrained(sam_dir)
    Sam2Processor(
        image_processor=Sam2ImageProcessor(
            size={"height": 128, "width": 128}, mask_size={"height": 32, "width": 32}
        )
    ).save_pretrained(sam_dir)
    return detector_dir, sam_dir
