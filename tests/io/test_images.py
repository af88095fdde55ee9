"""read_color / read_depth / read_label_image: semrecon's pixel conventions and their errors."""

import cv2
import numpy as np
import pytest

from tasks.io.images import decode_depth, read_color, read_depth, read_label_image


def test_read_color_returns_rgb_uint8_whatever_opencv_decodes(tmp_path, write):
    rgb = write.solid((200, 30, 10))
    rgb[0, 0] = (1, 2, 3)
    out = read_color(write.png(tmp_path / "c.png", rgb))
    assert out.dtype == np.uint8 and out.shape == (write.H, write.W, 3)
    np.testing.assert_array_equal(out, rgb)


def test_read_color_drops_the_alpha_channel_of_rgba_png(tmp_path):
    bgra = np.zeros((2, 3, 4), np.uint8)
    bgra[..., 0], bgra[..., 2], bgra[..., 3] = 5, 250, 7  # B=5, R=250, alpha=7
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(read_color(tmp_path / "a.png")[0, 0], (250, 0, 5))


def test_read_depth_16bit_png_divides_by_depth_scale_and_keeps_zero_invalid(tmp_path, write):
    raw = np.array([[0, 1000, 2500], [65535, 1, 4000]], np.uint16)
    d = read_depth(write.png(tmp_path / "d.png", raw), depth_scale=1000.0)
    assert d.dtype == np.float32
    np.testing.assert_array_equal(d, np.float32([[0, 1.0, 2.5], [65.535, 0.001, 4.0]]))


def test_read_depth_marks_the_dataset_invalid_values_as_zero(tmp_path, write):
    raw = np.array([[65535, 1000]], np.uint16)
    d = read_depth(write.png(tmp_path / "d.png", raw), 1000.0, invalid_values=(65535,))
    np.testing.assert_array_equal(d, [[0.0, 1.0]])


def test_read_depth_reads_big_endian_16bit_pgm_exactly(tmp_path, write):
    raw = write.ramp(1000, step=257)  # high and low bytes differ: a byte swap would show
    d = read_depth(write.pgm16(tmp_path / "d.pgm", raw), 1000.0)
    np.testing.assert_array_equal(d, (raw / 1000.0).astype(np.float32))


def test_read_depth_turns_nan_inf_and_negative_float_depth_into_invalid(tmp_path):
    raw = np.array([[np.nan, np.inf, -1.0, 2.0]], np.float32)
    cv2.imwrite(str(tmp_path / "d.tiff"), raw)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.tiff", 1.0), [[0, 0, 0, 2.0]])


def test_missing_image_raises_file_not_found_naming_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_color(tmp_path / "nope.png")
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_depth(tmp_path / "nope.png", 1000.0)


def test_corrupt_image_raises_value_error_naming_the_file(tmp_path):
    (tmp_path / "bad.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")
    with pytest.raises(ValueError, match=r"bad\.jpg.*cannot decode"):
        read_color(tmp_path / "bad.jpg")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.png.*empty"):
        read_depth(tmp_path / "empty.png", 1000.0)


def test_depth_with_wrong_dtype_or_channels_is_rejected(tmp_path, write):
    write.png(tmp_path / "d8.png", np.full((2, 2), 7, np.uint8))
    with pytest.raises(ValueError, match=r"d8\.png.*8-bit"):
        read_depth(tmp_path / "d8.png", 1000.0)
    write.png(tmp_path / "rgb.png", write.solid((1, 2, 3)))
    with pytest.raises(ValueError, match=r"rgb\.png.*3 channels"):
        read_depth(tmp_path / "rgb.png", 1000.0)


def test_colour_with_wrong_dtype_or_channels_is_rejected(tmp_path, write):
    write.png(tmp_path / "grey.png", np.full((2, 2), 7, np.uint8))
    with pytest.raises(ValueError, match=r"grey\.png.*1 channel"):
        read_color(tmp_path / "grey.png")
    write.png(tmp_path / "c16.png", np.full((2, 2, 3), 700, np.uint16))
    with pytest.raises(ValueError, match=r"c16\.png.*uint16"):
        read_color(tmp_path / "c16.png")


def test_depth_scale_must_be_positive():
    with pytest.raises(ValueError, match="depth_scale"):
        decode_depth(cv2.imencode(".png", np.ones((1, 1), np.uint16))[1].tobytes(), 0.0)


def test_label_images_come_back_as_stored_integers(tmp_path, write):
    lab = np.array([[0, 1, 1357]], np.uint16)
    np.testing.assert_array_equal(read_label_image(write.png(tmp_path / "l.png", lab)), lab)
    write.png(tmp_path / "rgb.png", write.solid((1, 2, 3)))
    with pytest.raises(ValueError, match="channels"):
        read_label_image(tmp_path / "rgb.png")
