"""File names with poses, and robust image loading on every kind of bad or unusual input."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from textinplace.datasets.layout import LayoutError, Pose, format_name, list_images, load_eval_dataset, parse_pose
from textinplace.images import MAX_SIDE, ImageLoadError, load_image


def test_pose_round_trip_and_two_field_names():
    pose = Pose(12.5, -3.25, -2, 270.0)
    assert parse_pose(format_name(pose, "view7")) == pose
    assert parse_pose("@550000.12@4170000.50@10@S@37.1@-122.3@pano@@.jpg") == Pose(550000.12, 4170000.50, 0, None)


@pytest.mark.parametrize("name", ["frame_0001.jpg", "@a@b@1@0@x@.jpg", "@1.0@.jpg"])
def test_names_without_coordinates_are_refused_with_the_file_named(name):
    with pytest.raises(LayoutError, match=name.replace(".", r"\.")):
        parse_pose(name)


def test_empty_folder_and_missing_database(tmp_path):
    (tmp_path / "queries").mkdir()
    with pytest.raises(LayoutError, match="no images found"):
        list_images(tmp_path / "queries")
    Image.new("RGB", (64, 64)).save(tmp_path / "queries" / format_name(Pose(0, 0), "q"))
    with pytest.raises(LayoutError, match="'database/' is missing"):
        load_eval_dataset(tmp_path)


def save(tmp_path, name, image, **kwargs):
    path = tmp_path / name
    image.save(path, **kwargs)
    return path


def test_grayscale_rgba_palette_and_16_bit_become_rgb8(tmp_path):
    gray = load_image(save(tmp_path, "g.png", Image.new("L", (64, 48), 100)))
    assert gray.shape == (48, 64, 3) and gray.dtype == np.uint8 and gray[0, 0, 0] == 100
    rgba = Image.new("RGBA", (64, 48), (255, 0, 0, 0))
    assert tuple(load_image(save(tmp_path, "a.png", rgba))[0, 0]) == (255, 255, 255)  # transparent -> white
    deep = Image.fromarray(np.full((48, 64), 65535, np.uint16))
    assert load_image(save(tmp_path, "d.png", deep))[0, 0, 0] == 255
    palette = Image.new("P", (64, 48), 3)
    assert load_image(save(tmp_path, "p.png", palette)).shape == (48, 64, 3)


def test_exif_rotation_is_applied(tmp_path):
    image = Image.new("RGB", (80, 40), (0, 0, 0))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to view
    path = save(tmp_path, "r.jpg", image, exif=exif)
    assert load_image(path).shape == (80, 40, 3)


def test_truncated_non_image_tiny_and_missing_files_name_the_file(tmp_path):
    good = save(
        tmp_path, "full.jpg", Image.fromarray(np.random.default_rng(0).integers(0, 255, (200, 200, 3), np.uint8))
    )
    truncated = tmp_path / "cut.jpg"
    truncated.write_bytes(good.read_bytes()[:600])
    text = tmp_path / "notes.jpg"
    text.write_text("not an image")
    tiny = save(tmp_path, "tiny.png", Image.new("RGB", (8, 8)))
    for path, message in (
        (truncated, "damaged or truncated"),
        (text, "not a readable image"),
        (tiny, "too small"),
        (tmp_path / "gone.jpg", "no such file"),
    ):
        with pytest.raises(ImageLoadError, match=message) as info:
            load_image(path)
        assert path.name in str(info.value)


def test_huge_images_are_downscaled_with_a_warning(tmp_path):
    path = save(tmp_path, "big.png", Image.new("RGB", (MAX_SIDE * 2, 100)))
    with pytest.warns(UserWarning, match="downscaled"):
        image = load_image(path)
    assert image.shape[1] == MAX_SIDE
