"""The open-vocabulary detector adapters (the grounding issue, `perception.hf`): the
caption and the post-processing as pure functions, and both adapters end to end on tiny
randomly initialised GroundingDINO and OWLv2 checkpoints that the test builds and saves (no
weights can be downloaded here). Thresholds at their floor keep every box of the random
models, so the glue is exercised on every output."""

from __future__ import annotations

import numpy as np
import pytest

from perception import GroundingError
from perception.detect import make
from perception.hf import caption, detections, label_of

transformers = pytest.importorskip("transformers")
torch = pytest.importorskip("torch")

VOCAB = ["black bowl", "plate"]


def test_the_caption_is_lower_case_phrases_each_ending_in_a_dot():
    assert caption(["Black Bowl", "plate", "plate."]) == "black bowl. plate."
    with pytest.raises(GroundingError, match="vocabulary is empty"):
        caption([])


def test_a_grounded_span_maps_back_to_its_phrase():
    assert label_of("black bowl", VOCAB) == "black bowl"
    assert label_of("bowl.", VOCAB) == "black bowl"          # a part of the phrase
    assert label_of("black bowl plate [SEP]", VOCAB) == "black bowl"   # most words shared
    assert label_of("[unk] [sep]", VOCAB) is None


def test_post_processing_keeps_phrases_over_the_threshold_clipped_to_the_image():
    out = detections([0.9, 0.2, 0.5, 0.8], [[-5, 2, 30, 40], [0, 0, 5, 5], [10, 10, 20, 90], [3, 3, 3, 9]],
                     ["plate", "plate", None, "black bowl"], (48, 64), threshold=0.25)
    assert [(d.label, d.box) for d in out] == [("plate", (0.0, 2.0, 30.0, 40.0))]  # the empty box is dropped


def _gdino(folder):
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "black", "bowl", "plate"]
    tokenizer = transformers.BertTokenizerFast(vocab={w: i for i, w in enumerate(words)})
    images = transformers.GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 64})
    swin = transformers.SwinConfig(image_size=64, patch_size=4, embed_dim=8, depths=[1, 1, 1, 1],
                                   num_heads=[1, 1, 1, 1], window_size=2, out_indices=[2, 3, 4])
    bert = transformers.BertConfig(vocab_size=len(words), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                   intermediate_size=16, max_position_embeddings=64)
    config = transformers.GroundingDinoConfig(
        backbone_config=swin, text_config=bert, d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=16,
        decoder_ffn_dim=16, encoder_attention_heads=2, decoder_attention_heads=2, num_queries=8,
        num_feature_levels=3, max_text_len=32, encoder_n_points=1, decoder_n_points=1)
    transformers.GroundingDinoForObjectDetection(config).save_pretrained(folder)
    transformers.GroundingDinoProcessor(image_processor=images, tokenizer=tokenizer).save_pretrained(folder)


def _owlv2(folder):
    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {t: i for i, t in enumerate(["<|startoftext|>", "<|endoftext|>", "!", *letters,
                                         *(c + "</w>" for c in letters)])}
    tokenizer = transformers.CLIPTokenizerFast(vocab=vocab, merges=[], model_max_length=16)
    config = transformers.Owlv2Config(
        text_config={"vocab_size": len(vocab), "hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2,
                     "intermediate_size": 16, "max_position_embeddings": 16, "bos_token_id": 0, "eos_token_id": 1,
                     "pad_token_id": 1},
        vision_config={"hidden_size": 16, "num_hidden_layers": 1, "num_attention_heads": 2, "intermediate_size": 16,
                       "image_size": 32, "patch_size": 8},
        projection_dim=16)
    transformers.Owlv2ForObjectDetection(config).save_pretrained(folder)
    images = transformers.Owlv2ImageProcessor(size={"height": 32, "width": 32})
    transformers.Owlv2Processor(image_processor=images, tokenizer=tokenizer).save_pretrained(folder)


@pytest.mark.parametrize("kind,build", [("grounding-dino", _gdino), ("owlv2", _owlv2)])
def test_an_adapter_round_trips_on_a_tiny_random_checkpoint(tmp_path, kind, build):
    torch.manual_seed(0)
    build(tmp_path)
    detector = make(f"{kind}:{tmp_path}")
    assert detector.spec == f"{kind}:{tmp_path}"
    rgb = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    assert all(d.score >= 0.25 for d in detector.detect(rgb, VOCAB))   # the default thresholds hold
    detector.threshold, detector.text_threshold = -1.0, 0.0   # every box of the random model
    found = detector.detect(rgb, VOCAB)
    assert found and all(d.label in VOCAB for d in found)
    assert all(0 <= d.box[0] < d.box[2] <= 64 and 0 <= d.box[1] < d.box[3] <= 48 for d in found)
    assert [d.score for d in found] == sorted((d.score for d in found), reverse=True)
    with pytest.raises(GroundingError, match="RGB image"):
        detector.detect(rgb[..., 0], VOCAB)


def test_a_folder_without_a_checkpoint_is_named(tmp_path):
    with pytest.raises(GroundingError, match="no loadable GroundingDinoForObjectDetection"):
        make(f"grounding-dino:{tmp_path}")
