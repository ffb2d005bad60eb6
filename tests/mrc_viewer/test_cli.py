"""``mrc-viewer``'s range checks of its flags (mrc_viewer/cli.py): the messages argparse prints."""

from __future__ import annotations

import pytest

from mrc_viewer.cli import build_parser

_QUALITY = "expected a quality in 1..100, got"
_SHARE = "expected a number in [0, 1], got"


@pytest.mark.parametrize(
    ("command", "flag", "text", "message"),
    [
        ("run", "--jpeg", "x", f"{_QUALITY} 'x'"),
        ("run", "--jpeg", "0", f"{_QUALITY} 0"),
        ("run", "--jpeg", "101", f"{_QUALITY} 101"),
        ("run", "--opacity", "x", f"{_SHARE} 'x'"),
        ("run", "--opacity", "1.5", f"{_SHARE} 1.5"),
        ("run", "--opacity", "nan", f"{_SHARE} nan"),
        ("export", "--opacity", "-0.1", f"{_SHARE} -0.1"),
    ],
)
def test_out_of_range_flags_are_refused_by_name(command, flag, text, message, capsys) -> None:
    inputs = ["seq"] if command == "run" else ["r.npz", "seq"]
    with pytest.raises(SystemExit, match=r"^2$"):
        build_parser().parse_args([command, *inputs, flag, text])
    err = capsys.readouterr().err
    assert err.endswith(f"\nmrc-viewer {command}: error: argument {flag}: {message}\n"), err


@pytest.mark.parametrize(
    ("argv", "key", "value"),
    [
        (["run", "seq", "--jpeg", "1"], "jpeg", 1),
        (["run", "seq", "--jpeg", "100"], "jpeg", 100),
        (["run", "seq", "--opacity", "0"], "opacity", 0.0),
        (["run", "seq", "--opacity", "1"], "opacity", 1.0),
        (["export", "r.npz", "seq", "--opacity", "0.25"], "opacity", 0.25),
    ],
)
def test_the_ends_of_the_ranges_are_allowed(argv, key, value) -> None:
    got = getattr(build_parser().parse_args(argv), key)
    assert got == value and type(got) is type(value)
