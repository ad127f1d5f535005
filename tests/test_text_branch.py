"""The torch recogniser, the adapter and the bridge: equivalence with the ONNX recogniser and at
initialisation, and one training step. Drawn images only; no shared data."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image, ImageDraw, ImageFont

from textinplace.text import recognizer as rec
from textinplace.text.bridge import (
    Adapter,
    BranchInput,
    Bridge,
    TextBranch,
    homographies,
    reading_quads,
    rectify,
    step_columns,
)
from textinplace.text.onnx_models import session

FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf"


def word_image(text: str, size: tuple[int, int] = (160, 40)) -> np.ndarray:
    """A dark word on a light background, BGR uint8 (h, w, 3)."""
    image = Image.new("RGB", size, (235, 232, 220))
    ImageDraw.Draw(image).text((8, 4), text, fill=(20, 20, 30), font=ImageFont.truetype(FONT, 28))
    return np.ascontiguousarray(np.asarray(image)[:, :, ::-1])


@pytest.fixture(scope="module")
def torch_recognizer():
    torch.set_num_threads(1)
    return rec.TorchRecognizer().eval()


@pytest.fixture(scope="module")
def rapidocr_recognizer():
    """rapidocr's own PP-OCRv6 recogniser (its file, its session, its loop): the reference."""
    import logging

    from rapidocr import RapidOCR

    logging.getLogger("RapidOCR").setLevel(logging.ERROR)
    return RapidOCR(params={"Global.log_level": "error"})._load_rec_model()  # rapidocr is pinned to 3.10.0


@pytest.fixture(scope="module")
def drawn_batch():
    crops = [word_image("Room 402"), word_image("EXIT", (90, 36)), word_image("B1", (60, 40))]
    return rec.prepare(crops)


def test_prepare_is_rapidocr_resize_norm_img(drawn_batch, rapidocr_recognizer):
    batch, widths = drawn_batch
    ratio = max(320 / 48, 160 / 40)
    crop = word_image("EXIT", (90, 36))
    assert np.array_equal(batch[1], rapidocr_recognizer.resize_norm_img(crop, ratio))
    assert batch.shape == (3, 3, 48, 320) and widths == [192, 120, 72]


def test_torch_recognizer_equals_onnx(torch_recognizer, drawn_batch):
    batch, _ = drawn_batch
    reference = session(rec.recognizer_model()).run(None, {"x": batch})[0]
    with torch.no_grad():
        features, logits = torch_recognizer(torch.from_numpy(batch))
    probabilities = torch.softmax(logits, -1).numpy()
    assert features.shape == (3, 40, rec.FEATURE_DIM) and probabilities.shape == reference.shape
    assert np.abs(probabilities - reference).max() < 1e-4  # measured 1e-5 on 60 real ICDAR crops
    assert np.array_equal(probabilities.argmax(-1), reference.argmax(-1))
    assert np.abs(rec.frozen_features(batch) - features.numpy()).max() < 1e-3
    assert rec.greedy_decode(logits)[0] == "Room 402"


def test_torch_recognizer_rejects_wrong_input(torch_recognizer):
    with pytest.raises(ValueError, match="48"):
        torch_recognizer(torch.zeros(1, 3, 32, 128))


def test_the_whole_recogniser_trains_with_finite_gradients_and_frozen_constants(drawn_batch):
    """trainable=True: the weights (first conv to CTC head) get finite gradients; the graph's one-element
    constants (LayerNorm's exponent 2, epsilons) and the batch-norm statistics stay out of training."""
    torch.manual_seed(0)
    model = rec.TorchRecognizer(trainable=True)
    batch, widths = drawn_batch
    _, logits = model(torch.from_numpy(batch))
    targets = [rec.encode(t) for t in ("Room 402", "EXIT", "B1")]
    loss = torch.nn.functional.ctc_loss(
        logits.log_softmax(-1).transpose(0, 1),
        torch.tensor(sum(targets, [])),
        torch.tensor([rec.valid_steps(w, logits.shape[1]) for w in widths]),
        torch.tensor([len(t) for t in targets]),
    )
    loss.backward()
    first_conv = model.body.initializer(rec.recognizer_model().graph.node[0].input[1])
    assert first_conv.requires_grad and first_conv.grad is not None and first_conv.grad.abs().sum() > 0
    assert model.head.weight.grad is not None and torch.isfinite(model.head.weight.grad).all()
    statistics = [
        n.input[k] for n in rec.recognizer_model().graph.node if n.op_type == "BatchNormalization" for k in (3, 4)
    ]
    assert statistics and all(model.body.initializer(name).grad is None for name in statistics)
    for name, param in model.body.named_parameters():
        assert param.requires_grad == (param.numel() > 1), name
        assert param.grad is None or torch.isfinite(param.grad).all(), name


def test_encode_and_decode_roundtrip():
    indices = rec.encode("Exit 2F")
    assert (
        indices is not None
        and rec.greedy_decode(torch.nn.functional.one_hot(torch.tensor([indices]), 18710))[0] == "Exit 2F"
    )
    assert rec.encode("") is None


def whole_quads(crops: list[np.ndarray]) -> np.ndarray:
    return np.array([[[0, 0], [c.shape[1], 0], [c.shape[1], c.shape[0]], [0, c.shape[0]]] for c in crops], np.float32)


def test_read_crops_equals_rapidocr(rapidocr_recognizer):
    from rapidocr.cal_rec_boxes import CalRecBoxes
    from rapidocr.ch_ppocr_rec import TextRecInput

    crops = [word_image("Room 402"), word_image("EXIT", (90, 36))]
    texts, scores, words = rec.read_crops(crops, whole_quads(crops), True, rec.shipped_probabilities)
    expected = rapidocr_recognizer(TextRecInput(img=crops, return_word_box=True))
    assert texts == tuple(expected.txts) and np.allclose(scores, expected.scores, atol=1e-4)
    assert [w[0] for w in words[0]] == ["Room", "402"]
    for crop, line in zip(crops, words):  # the same word boxes as rapidocr's for each crop alone
        alone = rapidocr_recognizer(TextRecInput(img=[crop], return_word_box=True))
        boxes = CalRecBoxes()([crop], whole_quads([crop]), alone).word_results[0]
        assert [w for w, _, _ in line] == [w for w, _, _ in boxes]
        assert np.allclose([b for _, _, b in line], [b for _, _, b in boxes])


def test_batched_reading_equals_one_crop_at_a_time():
    """Eight crops of four input widths, four wider than 320 (two of them of one width), read in batches."""
    crops = [
        word_image("Room 402"),
        word_image("EXIT", (90, 36)),
        word_image("B1", (60, 40)),
        word_image("Stairs to 3F", (330, 40)),
        word_image("Stairs to 4F", (330, 40)),
        word_image("Lift lobby 5", (360, 40)),
        word_image("402", (70, 40)),
        word_image("Way out 12", (400, 40)),
    ]
    assert len({rec.input_width(c.shape) for c in crops}) == 4
    calls = []

    def counted(batch, indices, widths):
        calls.append(len(indices))
        return rec.shipped_probabilities(batch, indices, widths)

    texts, scores, words = rec.read_crops(crops, whole_quads(crops), True, counted)
    assert sorted(calls) == [1, 1, 2, 4]  # width 320 (four crops), 396 (two), 432 and 480 (one each)
    for index, crop in enumerate(crops):
        one_text, one_score, one_words = rec.read_crops([crop], whole_quads([crop]), True, rec.shipped_probabilities)
        assert texts[index] == one_text[0]
        assert abs(scores[index] - one_score[0]) <= 1e-5
        assert [w for w, _, _ in words[index]] == [w for w, _, _ in one_words[0]]
        assert np.allclose([b for _, _, b in words[index]], [b for _, _, b in one_words[0]])
    assert texts[:2] == ("Room 402", "EXIT") and texts[3] == "Stairs to 3F"


def test_a_short_line_is_read_from_a_narrower_width():
    """A door plate (70 x 40: 84 columns at the network's 48 rows) is read from ``min_width`` columns, not
    padded to 320; a line wider than both is read as before."""
    crops = [word_image("402", (70, 40)), word_image("B1", (60, 40)), word_image("Stairs to 3F", (330, 40))]
    widths = []

    def counted(batch, indices, sizes):
        widths.append(batch.shape[3])
        return rec.shipped_probabilities(batch, indices, sizes)

    padded, _, _ = rec.read_crops(crops, whole_quads(crops), True, counted)
    assert widths == [320, 396]  # both plates in one batch at rapidocr's 320
    narrow, _, words = rec.read_crops(crops, whole_quads(crops), True, counted, min_width=128)
    assert widths[2:] == [128, 396]
    assert narrow == padded and narrow[:2] == ("402", "B1")
    assert words[0][0][0] == "402"


def test_homography_maps_the_unit_square_to_the_quad():
    quad = torch.tensor([[[10.0, 5.0], [50.0, 8.0], [48.0, 30.0], [12.0, 25.0]]])
    h = homographies(quad)[0].double()
    for (u, v), corner in zip([(0, 0), (1, 0), (1, 1), (0, 1)], quad[0].double()):
        p = h @ torch.tensor([u, v, 1.0], dtype=torch.float64)
        assert torch.allclose(p[:2] / p[2], corner, atol=1e-6)


def test_rectify_reads_an_axis_aligned_box():
    ramp = torch.arange(64.0).repeat(32, 1)[None, None]  # value = x column, (1, 1, 32, 64)
    quad = reading_quads(np.array([[[16, 8], [48, 8], [48, 24], [16, 24]]]), (64, 32), (64, 32))
    crop = rectify([ramp], torch.from_numpy(quad), torch.tensor([[0.0, 0.5, 1.0]]), rows=2)
    assert crop.shape == (1, 1, 2, 3)
    assert torch.allclose(crop[0, 0, 0], torch.tensor([15.5, 31.5, 47.5]), atol=1e-4)  # pixel centres at x + 0.5
    quads = reading_quads(
        np.array([[[16, 8], [48, 8], [48, 24], [16, 24]], [[0, 0], [30, 4], [28, 30], [2, 20]]]), (64, 32), (64, 32)
    )
    columns = torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.4, 0.9]])
    both = rectify([ramp], torch.from_numpy(quads), columns, rows=2)
    for i in range(2):  # a batch of words samples each word as it would be alone
        alone = rectify([ramp], torch.from_numpy(quads[i : i + 1]), columns[i : i + 1], rows=2)
        assert torch.allclose(both[i : i + 1], alone)


def test_reading_quads_turns_tall_boxes_like_crop_quad():
    tall = np.array([[[0, 0], [10, 0], [10, 40], [0, 40]]], np.float32)
    assert np.allclose(reading_quads(tall, (100, 100), (100, 100))[0][0], [-0.8, -1.0])  # starts at the top-right


def test_untrained_adapter_and_bridge_leave_the_logits_unchanged():
    torch.manual_seed(0)
    features = torch.randn(2, 40, rec.FEATURE_DIM)
    columns, valid = step_columns([200, 96], 40)
    crop = torch.randn(2, 144, 4, 40)
    expected = rec.head_logits(features)
    for mode in ("adapter", "bridge"):
        logits = TextBranch(mode)(BranchInput(features, valid, crop))
        assert torch.equal(logits, expected)
    assert torch.equal(Adapter()(features), features)
    assert torch.equal(Bridge()(crop, valid), torch.zeros_like(features))


def test_bridge_checks_its_inputs():
    with pytest.raises(ValueError, match="bridge"):
        Bridge()(torch.zeros(2, 144, 3, 40), torch.ones(2, 40, dtype=torch.bool))
    with pytest.raises(ValueError, match="crops"):
        TextBranch("bridge")(BranchInput(torch.zeros(1, 40, 120), torch.ones(1, 40, dtype=torch.bool)))
    with pytest.raises(ValueError, match="mode"):
        TextBranch("other")


def _drawn_samples(with_crops: bool) -> list:
    from textinplace.training.text_branch import WordSample

    samples = []
    for text, size in (("Room 402", (160, 40)), ("EXIT", (90, 36)), ("B1", (60, 40))):
        batch, widths = rec.prepare([word_image(text, size)])
        features = rec.frozen_features(batch)[0]
        crop = np.random.default_rng(len(text)).normal(size=(144, 4, features.shape[0])).astype(np.float16)
        target = "Roam 4O2" if text == "Room 402" else text  # a label the recogniser disagrees with
        samples.append(WordSample(features, widths[0], rec.encode(target), target, crop if with_crops else None))
    return samples


@pytest.mark.parametrize("mode", ["adapter", "bridge"])
def test_one_training_step_changes_the_weights_and_lowers_the_loss(mode):
    from textinplace.training.text_branch import collate, ctc_loss

    torch.manual_seed(0)
    samples = _drawn_samples(with_crops=mode == "bridge")
    branch = TextBranch(mode)
    before = {k: v.clone() for k, v in branch.state_dict().items()}
    optimizer = torch.optim.AdamW(branch.parameters(), lr=1e-3)
    inputs, steps = collate(samples, mode == "bridge")
    losses = []
    for _ in range(3):
        loss = ctc_loss(branch(inputs), samples, steps)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    after = branch.state_dict()
    assert not torch.equal(before["adapter.fc2.weight"], after["adapter.fc2.weight"])
    if mode == "bridge":
        assert not torch.equal(before["bridge.out.weight"], after["bridge.out.weight"])
    final = float(ctc_loss(branch(inputs), samples, steps).detach())
    assert final < losses[0]


def test_word_accuracy_and_saved_branch(tmp_path):
    from textinplace.text.bridge import load_text_branch
    from textinplace.training.text_branch import train_branch, word_accuracy

    samples = _drawn_samples(with_crops=False)
    assert word_accuracy(None, samples)["accuracy"] == pytest.approx(100 * 2 / 3, abs=0.01)
    branch = TextBranch("adapter")
    history = train_branch(branch, samples, epochs=2, batch_size=3, lr=1e-3, validation=samples)
    assert len(history) == 2 and {"loss", "accuracy"} <= set(history[0])
    branch.save(tmp_path / "text_adapter.pt")
    loaded = load_text_branch("adapter", tmp_path / "text_adapter.pt")
    assert all(torch.equal(a, b) for a, b in zip(branch.state_dict().values(), loaded.state_dict().values()))
    with pytest.raises(ValueError, match="not 'bridge'"):
        load_text_branch("bridge", tmp_path / "text_adapter.pt")
    with pytest.raises(FileNotFoundError, match="train-text"):
        load_text_branch("adapter", tmp_path / "missing.pt")


@pytest.mark.parametrize("mode", ["adapter", "bridge"])
def test_spotter_with_an_untrained_branch_reads_what_the_recogniser_reads(mode, tmp_path):
    from scenes import draw_place

    from textinplace.text.spotter import PPOCRDetector, TextSpotter

    image = draw_place(1, 4)
    detector = PPOCRDetector(640)
    plain = TextSpotter(detector).spot(image)
    TextBranch(mode).save(tmp_path / "branch.pt")
    from textinplace.text.bridge import load_text_branch

    spotter = TextSpotter(detector, branch=load_text_branch(mode, tmp_path / "branch.pt"))
    branched = spotter.spot(image)
    assert [b.text for b in branched] == [b.text for b in plain] == ["402"]
    assert np.allclose([b.score for b in branched], [b.score for b in plain], atol=1e-3)
    assert np.allclose([b.quad for b in branched], [b.quad for b in plain])


def test_fingerprint_ignores_an_off_text_branch_and_hashes_the_weights(tmp_path):
    import hashlib
    import json
    from dataclasses import asdict

    from textinplace.config import BEFORE_READING_SETTINGS, ModelConfig

    payload = asdict(ModelConfig())
    del payload["text_branch"], payload["text_weights"]
    for name, value in BEFORE_READING_SETTINGS.items():  # settings still at their old value are not hashed
        if payload[name] == value:
            del payload[name]
    assert ModelConfig().fingerprint() == hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]
    TextBranch("adapter").save(tmp_path / "a.pt")
    with_branch = ModelConfig(text_branch="adapter", text_weights=str(tmp_path / "a.pt"))
    assert with_branch.fingerprint() != ModelConfig().fingerprint()


def test_word_list_split_and_pairs(tmp_path):
    import cv2

    from textinplace.training.text_branch import holdout_split, read_word_list, word_pairs

    for number, (text, size) in enumerate((("EXIT", (90, 36)), ("B1", (60, 40)), ("402", (70, 30))), start=1):
        cv2.imwrite(str(tmp_path / f"word_{number}.png"), word_image(text, size))
    (tmp_path / "gt.txt").write_text(
        '\ufeffword_1.png, "EXIT"\nword_2.png, "B1"\nword_3.png, "4,02"\n', encoding="utf-8"
    )
    items = read_word_list(tmp_path)
    assert [t for _, t in items] == ["EXIT", "B1", "4,02"]
    train, held = holdout_split(100, 0.12, seed=0)
    assert len(held) == 12 and sorted(np.concatenate([train, held]).tolist()) == list(range(100))
    assert np.array_equal(held, holdout_split(100, 0.12, seed=0)[1])
    lines = word_pairs(items, 4, seed=0)
    for image, text in lines:
        first, second = text.split(" ", 1)
        assert image.ndim == 3 and image.shape[0] in (36, 40) and first != second
    (tmp_path / "gt.txt").write_text("word_1.png EXIT\n", encoding="utf-8")
    with pytest.raises(ValueError, match="line 1"):
        read_word_list(tmp_path)


def test_train_text_cli_rejects_a_bad_mode_and_missing_words(tmp_path):
    from typer.testing import CliRunner

    from textinplace.cli import app

    runner = CliRunner()
    result = runner.invoke(app, ["train-text", str(tmp_path), "--out", str(tmp_path / "out"), "--mode", "nope"])
    assert result.exit_code == 2 and "expected adapter, bridge or both" in result.output
    result = runner.invoke(app, ["train-text", str(tmp_path / "absent"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
