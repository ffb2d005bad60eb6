"""The frame-list grammar (mrc/frames.py): parse, format back, safe names."""

from __future__ import annotations

import pytest

from mrc.errors import InputError
from mrc.frames import format_frame_ranges, parse_frame_range, safe_name


@pytest.mark.parametrize("text", ["0-3", "5", "0-2,5", "7-8,0-2, 5", "3,3,3"])
def test_format_is_the_inverse_of_parse(text: str) -> None:
    idx = parse_frame_range(text, 10)
    assert parse_frame_range(format_frame_ranges(idx), 10) == idx


def test_format_styles() -> None:
    assert format_frame_ranges([0, 1, 2, 5, 7, 8]) == "0-2,5,7-8"
    assert format_frame_ranges([0, 1, 2, 5], sep=", ") == "0-2, 5"
    assert format_frame_ranges([]) == "" and format_frame_ranges((), empty="none") == "none"


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("5-x", r"^train: expected A-B or a comma-separated list"),
        ("4-1", r"^train: range '4-1' ends before it starts"),
        ("0-10", r"^train: frame 10 is out of range for 10 frames \(0\.\.9\)"),
    ],
)
def test_bad_ranges_name_the_parameter(text: str, match: str) -> None:
    with pytest.raises(InputError, match=match) as info:
        parse_frame_range(text, 10, name="train")
    assert info.value.param == "train"


def test_safe_name() -> None:
    assert safe_name("liver/run 1.dcm") == "liver_run_1.dcm"
    assert safe_name("..") == "run" and safe_name("", default="upload") == "upload"
    assert safe_name(".hidden") == "hidden"


@pytest.mark.parametrize(
    ("kwargs", "text", "expected"),
    [
        ({}, "seq-mrc+static", "seq-mrc_static"),  # '+' only where a caller keeps it
        ({"keep": "+"}, "seq-mrc+static", "seq-mrc+static"),
        ({"keep": "+"}, "_x._", "x"),
        ({"keep": "+", "strip": "_", "default": "x"}, "J. Smith Jr.", "J._Smith_Jr."),
        ({"keep": "+", "strip": "_", "default": "x"}, "  _x_ ", "x"),
        ({"keep": "+", "strip": "_", "default": "x"}, "\u00e9", "x"),
    ],
)
def test_safe_name_keep_and_strip(kwargs: dict, text: str, expected: str) -> None:
    assert safe_name(text, **kwargs) == expected
