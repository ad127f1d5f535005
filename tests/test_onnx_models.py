"""The shipped PP-OCRv6 files with their subnormal weights flushed: the same outputs as rapidocr's files; the
detector read coarse to fine."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import onnx
import pytest
from PIL import Image, ImageDraw, ImageFont

from textinplace.images import resize_long_side
from textinplace.text import recognizer as rec
from textinplace.text.onnx_models import (
    DETECTOR_FILE,
    RECOGNIZER_FILE,
    Cancel,
    ReadCancelled,
    cancellable,
    flush_subnormals,
    rapidocr_models_dir,
    run_model,
    session,
    shipped_model,
)
from textinplace.text.spotter import NORMALISATIONS, PPOCRDetector, TextSpotter, _merge_boxes

FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf"


def wall_with_plate(size, wall, plate, text_at, font_px: int, text: str = "Room 402") -> np.ndarray:
    """An RGB (H, W, 3) wall of ``size`` (W, H) and colour ``wall`` with a plate in the box ``plate``
    (x0, y0, x1, y1) reading ``text`` from ``text_at`` (x, y) in ``font_px`` pixels."""
    image = Image.new("RGB", size, wall)
    draw = ImageDraw.Draw(image)
    draw.rectangle(plate, fill=(240, 240, 235))
    draw.text(text_at, text, fill=(20, 20, 30), font=ImageFont.truetype(FONT, font_px))
    return np.asarray(image)


@pytest.fixture(scope="module")
def sign() -> np.ndarray:
    """An RGB (200, 320, 3) wall with a room plate."""
    return wall_with_plate((320, 200), (200, 196, 186), (60, 60, 250, 130), (80, 70), 34)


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
    whole = detector.whole_probability(network_input)
    assert reference.shape == full.shape == cut.shape == whole.shape == (1, 1, 192, 320)
    assert reference.max() > 0.9  # the plate is found
    assert np.abs(full - reference).max() <= 1e-5
    assert np.abs(cut - reference).max() <= 1e-5
    assert np.abs(whole - cut).max() <= 1e-5


@pytest.mark.parametrize("normalisation", ["half", "imagenet"])
def test_the_detector_input_is_the_plain_formula_exactly(sign, normalisation):
    detector = PPOCRDetector(320, normalisation=normalisation)
    resized = resize_long_side(sign, 320, multiple=32)
    mean, std = NORMALISATIONS[normalisation]
    plain = ((resized[:, :, ::-1].astype(np.float32) / 255.0 - mean) / std).transpose(2, 0, 1)[None]
    network_input = detector.prepare(sign)
    assert network_input.dtype == np.float32 and network_input.flags.c_contiguous
    assert np.array_equal(network_input, plain)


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


def test_the_spotter_trims_the_punctuation_at_the_ends_of_its_words():
    plate = wall_with_plate((360, 200), (200, 196, 186), (30, 60, 330, 130), (45, 70), 34, "(Room 402.)")
    detector = PPOCRDetector(320)
    assert [t.text for t in TextSpotter(detector, trim_punctuation=False).spot(plate)] == ["(Room", "402.)"]
    assert [t.text for t in TextSpotter(detector).spot(plate)] == ["Room", "402"]  # the default


@pytest.fixture(scope="module")
def corridor_wall() -> np.ndarray:
    """An RGB (720, 1280, 3) wall with one small room plate near its top right."""
    return wall_with_plate((1280, 720), (170, 176, 168), (900, 150, 1060, 200), (915, 158), 28)


def test_coarse_to_fine_reads_the_plate_from_its_region_only(corridor_wall):
    full, regional = PPOCRDetector(960), PPOCRDetector(960, coarse_side=480)
    whole = full.probability(full.backbone(full.prepare(corridor_wall)))
    part = regional.regional_probability(corridor_wall)
    assert part.shape == whole.shape
    rows, cols = np.nonzero(part[0, 0] > 0)
    assert 0 < len(rows) < 0.2 * part[0, 0].size  # one region around the plate, not the frame
    text_whole, text_part = whole[0, 0] > 0.3, part[0, 0] > 0.3  # DB's threshold
    assert (text_whole & text_part).sum() / (text_whole | text_part).sum() > 0.8  # a crop sees less context
    spotters = [TextSpotter(detector) for detector in (full, regional)]
    assert [t.text for t in spotters[1].spot(corridor_wall)] == [t.text for t in spotters[0].spot(corridor_wall)]
    assert "402" in " ".join(t.text for t in spotters[1].spot(corridor_wall))
    blank = np.full_like(corridor_wall, 170)
    assert not regional.regional_probability(blank).any() and spotters[1].spot(blank) == []


def test_overlapping_regions_merge_and_disjoint_ones_stay():
    boxes = [(0, 0, 64, 64), (32, 32, 96, 96), (200, 200, 232, 232), (96, 0, 128, 32)]
    assert sorted(_merge_boxes(boxes)) == [(0, 0, 96, 96), (96, 0, 128, 32), (200, 200, 232, 232)]
    with pytest.raises(ValueError, match="coarse detector side"):
        PPOCRDetector(640, coarse_side=960)


def test_the_direction_classifier_turns_an_upside_down_plate():
    plate = wall_with_plate((360, 200), (200, 196, 186), (30, 60, 330, 130), (45, 70), 34)
    upside_down = np.ascontiguousarray(plate[::-1, ::-1])
    detector = PPOCRDetector(320)
    assert [t.text for t in TextSpotter(detector).spot(upside_down)] != ["Room", "402"]  # the default reads as cut
    turned = TextSpotter(detector, direction=True).spot(upside_down)
    assert [t.text for t in turned] == ["Room", "402"]
    room, number = (np.asarray(t.quad)[:, 0].mean() for t in turned)
    assert room > number  # upside down, "Room" is on the right: the words' boxes follow the turn
    assert [t.text for t in TextSpotter(detector, direction=True).spot(plate)] == ["Room", "402"]


def test_openvino_runs_the_detector_with_onnxruntimes_calls_and_reads_the_same_plate(corridor_wall):
    onnx_side, openvino_side = PPOCRDetector(960), PPOCRDetector(960, runtime="openvino")
    network_input = onnx_side.prepare(corridor_wall)
    whole = onnx_side.whole_probability(network_input)
    ov_whole = openvino_side.whole_probability(network_input)
    ov_cut = openvino_side.probability(openvino_side.backbone(network_input))
    assert ov_whole.shape == ov_cut.shape == whole.shape
    assert np.abs(ov_whole - whole).max() < 0.2  # bfloat16 on a CPU with AMX / AVX-512 BF16, else float32
    text, ov_text = whole[0, 0] > 0.3, ov_whole[0, 0] > 0.3
    assert (text & ov_text).sum() / (text | ov_text).sum() > 0.9
    words = [t.text for t in TextSpotter(openvino_side).spot(corridor_wall)]
    assert words == [t.text for t in TextSpotter(onnx_side).spot(corridor_wall)] and "402" in words
    other_shape = openvino_side.prepare(corridor_wall[:400])  # shapes stay dynamic
    assert openvino_side.whole_probability(other_shape).shape == (1, 1, *other_shape.shape[2:])
    ov_session = session(shipped_model(DETECTOR_FILE), "openvino")
    assert ov_session.precision in {"bf16", "f32"} and ov_session.get_inputs()[0].name == "x"
    inputs = [network_input, other_shape, network_input[:, :, :256], other_shape]
    alone = [ov_session.run(None, {"x": x})[0] for x in inputs]
    with ThreadPoolExecutor(2) as threads:  # calls at once from two threads: each on its own compiled copy
        together = list(threads.map(lambda x: ov_session.run(None, {"x": x})[0], inputs))
    assert all(np.array_equal(a, b) for a, b in zip(alone, together))
    with pytest.raises(ValueError, match="detector runtime 'tensorrt'"):
        PPOCRDetector(960, runtime="tensorrt")
    with pytest.raises(ValueError, match="runtime 'tensorrt'"):
        session(shipped_model(DETECTOR_FILE), "tensorrt")


def test_the_recogniser_on_openvino_reads_the_same_words(corridor_wall):
    detector = PPOCRDetector(960)
    words = [t.text for t in TextSpotter(detector).spot(corridor_wall)]
    assert [t.text for t in TextSpotter(detector, rec_runtime="openvino").spot(corridor_wall)] == words
    assert "402" in words
    with pytest.raises(ValueError, match="recogniser runtime 'tensorrt'"):
        TextSpotter(detector, rec_runtime="tensorrt")


@pytest.mark.parametrize("runtime", ["onnxruntime", "openvino"])
def test_a_cancelled_read_stops_inside_its_model_call_and_leaves_the_session_as_it_was(runtime):
    model = session(shipped_model(DETECTOR_FILE), runtime)
    feeds = {"x": np.random.default_rng(0).random((1, 3, 736, 1280), np.float32)}
    before = run_model(model, feeds)[0]  # no Cancel in force: a plain call
    cancel = Cancel()

    def read() -> None:
        with cancellable(cancel), pytest.raises(ReadCancelled):
            run_model(model, feeds)

    with ThreadPoolExecutor(1) as thread:
        started = time.perf_counter()
        stopped = thread.submit(read)
        time.sleep(0.02)
        cancel.cancel()
        stopped.result()
    whole = time.perf_counter() - started
    start = time.perf_counter()
    again = run_model(model, feeds)[0]
    assert np.array_equal(again, before)  # the stopped call left nothing behind
    assert getattr(model, "copies", 1) == 1  # and OpenVINO's next call ran in the same request, not a new copy
    assert whole < time.perf_counter() - start  # it stopped before a whole call's time
    with cancellable(cancel), pytest.raises(ReadCancelled):  # once cancelled, a later call does not start
        run_model(model, feeds)


def test_a_cancel_as_its_call_ends_is_over_before_the_next_call_starts():
    cancel, stopping, order = Cancel(), threading.Event(), []

    def stop() -> None:  # a runtime's stop that takes a while, reached as the call ends
        stopping.set()
        time.sleep(0.2)
        order.append("stopped")

    with ThreadPoolExecutor(1) as thread:
        with pytest.raises(ReadCancelled), cancel.running(stop):  # given up, though it had run to its end
            thread.submit(cancel.cancel)
            assert stopping.wait(5)
        order.append("next call")  # the session's next user: the stop must not reach it
    assert order == ["stopped", "next call"]
