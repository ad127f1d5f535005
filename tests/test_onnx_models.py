"""The shipped PP-OCRv6 files with their subnormal weights flushed: the same outputs as rapidocr's files."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from PIL import Image, ImageDraw, ImageFont

from textinplace.text import recognizer as rec
from textinplace.text.onnx_models import (
    DETECTOR_FILE,
    RECOGNIZER_FILE,
    flush_subnormals,
    rapidocr_models_dir,
    session,
    shipped_model,
)
from textinplace.text.spotter import PPOCRDetector

FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf"


@pytest.fixture(scope="module")
def sign() -> np.ndarray:
    """An RGB (200, 320, 3) wall with a room plate."""
    image = Image.new("RGB", (320, 200), (200, 196, 186))
    draw = ImageDraw.Draw(image)
    draw.rectangle((60, 60, 250, 130), fill=(240, 240, 235))
    draw.text((80, 70), "Room 402", fill=(20, 20, 30), font=ImageFont.truetype(FONT, 34))
    return np.asarray(image)


def test_flushing_finds_the_subnormal_weights_and_leaves_none():
    raw = onnx.load(str(rapidocr_models_dir() / DETECTOR_FILE))
    assert flush_subnormals(raw) == 255_958
    assert flush_subnormals(raw) == 0
    assert flush_subnormals(shipped_model(DETECTOR_FILE)) == 0


def test_fast_detector_and_its_cut_give_rapidocrs_probability_map(sign):
    detector = PPOCRDetector(long_side=320)
    network_input = detector.prepare(sign)
    reference = session(str(rapidocr_models_dir() / DETECTOR_FILE)).run(None, {"x": network_input})[0]
    full = session(shipped_model(DETECTOR_FILE)).run(None, {"x": network_input})[0]
    cut = detector.probability(detector.backbone(network_input))
    assert reference.shape == full.shape == cut.shape == (1, 1, 192, 320)
    assert reference.max() > 0.9  # the plate is found
    assert np.abs(full - reference).max() <= 1e-5
    assert np.abs(cut - reference).max() <= 1e-5


def test_fast_recogniser_gives_rapidocrs_probabilities():
    image = Image.new("RGB", (160, 40), (235, 232, 220))
    ImageDraw.Draw(image).text((8, 4), "EXIT 2F", fill=(20, 20, 30), font=ImageFont.truetype(FONT, 28))
    batch, _ = rec.prepare([np.ascontiguousarray(np.asarray(image)[:, :, ::-1])])
    reference = session(str(rapidocr_models_dir() / RECOGNIZER_FILE)).run(None, {"x": batch})[0]
    flushed = session(rec.recognizer_model()).run(None, {"x": batch})[0]
    assert np.abs(flushed - reference).max() <= 1e-5
    assert rec.greedy_decode(flushed) == ["EXIT 2F"]


def test_detector_normalisations_and_a_bad_name():
    image = np.zeros((32, 64, 3), np.uint8)
    image[..., 0] = 255  # red: the last channel of the BGR input
    half = PPOCRDetector(64).prepare(image)
    imagenet = PPOCRDetector(64, normalisation="imagenet").prepare(image)
    assert half.shape == imagenet.shape == (1, 3, 32, 64)
    assert np.allclose(half[0, :, 0, 0], [-1, -1, 1])
    assert np.allclose(imagenet[0, :, 0, 0], [-0.485 / 0.229, -0.456 / 0.224, (1 - 0.406) / 0.225])
    with pytest.raises(ValueError, match="normalisation 'rgb'"):
        PPOCRDetector(64, normalisation="rgb")
