"""Window/level, overlays and the PNG/MP4 exports (mrc_viewer/display.py, exports.py)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from mrc.errors import InputError
from mrc.io.paths import OutputError
from mrc.io.sequence import to_display_uint8
from mrc.run import RunResult
from mrc_viewer import exports
from mrc_viewer.cli import main as viewer_main
from mrc_viewer.display import (
    LOST_COLOR,
    LOW_CONFIDENCE_COLOR,
    PRESETS,
    ROADMAP_COLOR,
    parse_window,
    preset_window,
    render_overlay,
    window_level,
)
from mrc_viewer.exports import export_mp4, export_png_frames, prepare_export
from mrc_viewer.record.entities import CLASSES, ClassId

# ---------------------------------------------------------------- helpers


def _frames(t: int = 6, h: int = 48, w: int = 64, dtype=np.uint16, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(200, 3800, (t, h, w)).astype(dtype)


def _square_masks(t: int, h: int, w: int) -> np.ndarray:
    masks = np.zeros((t, h, w), bool)
    masks[:, h // 3: 2 * h // 3, w // 3: 2 * w // 3] = True
    return masks


def _run(t: int = 6, h: int = 48, w: int = 64, *, lost=(), low=(), method: str = "mrc"):
    lost_a = np.zeros(t, bool)
    lost_a[list(lost)] = True
    low_a = np.zeros(t, bool)
    low_a[list(low)] = True
    masks = _square_masks(t, h, w)
    masks[lost_a] = False
    reason = np.where(low_a, "expected error 1.31 mm > 1 mm", "")
    return RunResult(
        masks=masks, lost=lost_a, ms_per_frame=np.zeros(t), vascular_flows=np.zeros((t, 0, 2)),
        vascular_corners=np.zeros((0, 2)), reference=0, contrast_frames=(0, 1),
        learning_time_s=0.0, method=method, config={}, low_confidence=low_a,
        confidence_reason=reason,
    )


def _colour_count(img: np.ndarray, rgb) -> int:
    return int(np.all(img == np.asarray(rgb, np.uint8), axis=-1).sum())


# ---------------------------------------------------------------- window/level


def test_window_level_known_ramp_and_invert():
    ramp = np.arange(101, dtype=np.uint16)[None]
    out = window_level(ramp, 50.5, 101.0)
    assert out.dtype == np.uint8 and out.shape == ramp.shape
    assert out[0, 0] == 0 and out[0, 100] == 255 and out[0, 50] == 128
    assert np.all(np.diff(out[0].astype(int)) >= 0)
    inv = window_level(ramp, 50.5, 101.0, invert=True)
    np.testing.assert_array_equal(inv, 255 - out)
    # below and above the window saturate
    out2 = window_level(np.array([[0, 1000, 4000]], np.uint16), 1001.0, 2.0)
    assert out2.tolist() == [[0, 0, 255]]


def test_window_level_keeps_full_bit_depth_and_never_modifies_input():
    # Two 12-bit grey levels one apart: a narrow window separates them, so the frames were
    # not cut to 8 bits first.
    frames = np.array([[[2000, 2001], [2000, 2001]]], np.uint16)
    before = frames.copy()
    out = window_level(frames, 2001.0, 2.0)
    assert out.tolist() == [[[0, 255], [0, 255]]]
    np.testing.assert_array_equal(frames, before)
    u8 = np.arange(256, dtype=np.uint8).reshape(16, 16)
    copy = u8.copy()
    res = window_level(u8, *preset_window(u8, "full"), invert=True)
    np.testing.assert_array_equal(u8, copy)
    assert not np.shares_memory(res, u8)
    np.testing.assert_array_equal(res, 255 - u8)
    f = np.linspace(0.0, 10.0, 11, dtype=np.float32)[None]
    f[0, 3] = np.nan
    out_f = window_level(f, *preset_window(f, "full"))
    assert out_f[0, 0] == 0 and out_f[0, 10] == 255 and out_f[0, 3] == 0


def test_presets():
    frames = _frames()
    assert set(PRESETS) >= {"auto", "full", "contrast", "vessels", "default", "file"}
    # auto is the recordings' own window (to_display_uint8 without a file window)
    np.testing.assert_array_equal(window_level(frames, *preset_window(frames, "auto")),
                                  to_display_uint8(frames))
    np.testing.assert_array_equal(window_level(frames, *preset_window(frames, "default")),
                                  to_display_uint8(frames))
    # full clips nothing: the data range of 12-bit values, not the uint16 range
    c, w = preset_window(frames, "full")
    full = window_level(frames, c, w)
    assert full.min() == 0 and full.max() == 255
    assert w == pytest.approx(float(frames.max()) - float(frames.min()) + 1)
    assert preset_window(np.zeros((2, 2), np.uint8), "full") == (128.0, 256.0)
    # contrast is steeper than auto; vessels spends the levels on the dark end
    assert preset_window(frames, "contrast")[1] < preset_window(frames, "auto")[1]
    assert preset_window(frames, "vessels")[0] < preset_window(frames, "auto")[0]
    assert preset_window(frames, "file", file_window=(100.0, 50.0)) == (100.0, 50.0)
    assert preset_window(frames, "default", file_window=(100.0, 50.0)) == (100.0, 50.0)
    # the contrast-oriented presets leave the collimator's black outside out
    framed = np.zeros((4, 64, 64), np.uint16)
    framed[:, 16:48, 16:48] = _frames(4, 32, 32)
    inner = np.zeros((64, 64), bool)
    inner[16:48, 16:48] = True
    c, w = preset_window(framed, "auto")
    assert c - w / 2 < 1
    for preset in ("contrast", "vessels"):
        c, w = preset_window(framed, preset, fov_mask=inner)
        assert c - w / 2 > 200 and (c, w) == pytest.approx(preset_window(framed[:, 16:48, 16:48],
                                                                          preset, fov_mask=None))
    with pytest.raises(InputError, match=r"fov_mask: expected shape \(64, 64\)"):
        preset_window(framed, "contrast", fov_mask=inner[:10])
    assert parse_window("vessels") == "vessels" and parse_window(" 10,20 ") == (10.0, 20.0)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: window_level(np.zeros(5), 1, 2), r"expected a frame \(H, W\)"),
        (lambda: window_level(np.zeros((1, 1, 2, 2)), 1, 2), r"got shape \(1, 1, 2, 2\)"),
        (lambda: window_level(np.zeros((2, 2), bool), 1, 2), "dtype bool"),
        (lambda: window_level(np.zeros((2, 2)), 1, 0.5), "at least 1 grey level"),
        (lambda: window_level(np.zeros((2, 2)), np.nan, 2), "finite"),
        (lambda: preset_window(np.zeros((2, 2)), "bright"), "unknown preset 'bright'"),
        (lambda: preset_window(np.zeros((2, 2)), "file"), "no window of its own"),
        (lambda: parse_window("3"), "CENTER,WIDTH, got '3'"),
        (lambda: parse_window("3,0"), "WIDTH of at least 1"),
    ],
)
def test_window_bad_input(call, match):
    with pytest.raises(InputError, match=match):
        call()


# ---------------------------------------------------------------- overlays


def test_overlay_colours_match_the_recordings():
    colours = {cid: rgba[:3] for cid, _, rgba in CLASSES}
    assert ROADMAP_COLOR == colours[ClassId.ROADMAP]
    assert LOW_CONFIDENCE_COLOR == colours[ClassId.LOW_CONFIDENCE_ROADMAP] == (190, 90, 255)
    assert LOST_COLOR == (255, 40, 40)


def test_overlay_fill_outline_low_confidence_and_lost():
    gray = np.full((200, 300), 100, np.uint8)
    mask = np.zeros_like(gray, bool)
    mask[60:140, 90:210] = True
    fill = render_overlay(gray, mask, style="fill", opacity=1.0)
    assert fill.shape == (200, 300, 3) and fill.dtype == np.uint8
    assert np.all(fill[mask] == ROADMAP_COLOR) and np.all(fill[~mask] == 100)
    half = render_overlay(gray, mask, style="fill", opacity=0.5)
    assert half[100, 150].tolist() == [178, 90, 70]  # rint(0.5 * 100 + 0.5 * colour)
    outline = render_overlay(gray, mask, style="outline", opacity=1.0, thickness=2)
    coloured = np.all(outline == ROADMAP_COLOR, axis=-1)
    assert coloured[60, 150] and coloured[61, 150] and not coloured[62, 150]
    assert np.all(outline[100, 100:200] == 100)  # interior untouched
    assert coloured.sum() == mask.sum() - mask[62:138, 92:208].sum()
    low = render_overlay(gray, mask, style="fill", opacity=1.0, low_confidence=True,
                         reason="expected error 1.31 mm > 1 mm")
    assert np.all(low[100:104, 120:180] == LOW_CONFIDENCE_COLOR)
    assert _colour_count(low, ROADMAP_COLOR) == 0
    assert np.all(low[2, 10:290] == LOW_CONFIDENCE_COLOR)  # the violet frame, 2 px inside
    lost = render_overlay(gray, mask, style="fill", opacity=1.0, lost=True)
    assert np.all(lost[mask] == 100)  # no roadmap at all
    assert _colour_count(lost, ROADMAP_COLOR) == _colour_count(lost, LOW_CONFIDENCE_COLOR) == 0
    assert np.all(lost[0, 10:290] == LOST_COLOR)  # the red frame
    lost_low = render_overlay(gray, mask, style="fill", opacity=1.0, lost=True,
                              low_confidence=True)
    assert np.all(lost_low[mask] == 100) and _colour_count(lost_low, LOW_CONFIDENCE_COLOR) == 0
    np.testing.assert_array_equal(gray, 100)  # input untouched


def test_overlay_label_and_badge_text():
    gray = np.zeros((120, 200), np.uint8)
    mask = np.zeros_like(gray, bool)
    plain = render_overlay(gray, mask)
    assert plain.max() == 0
    labelled = render_overlay(gray, mask, frame_index=12, method="mrc")
    assert labelled[:30, :120].max() == 255 and labelled[40:].max() == 0
    lost = render_overlay(gray, mask, lost=True, frame_index=3, method="mrc")
    bottom = lost[80:118, 4:150]
    assert np.any((bottom[..., 0] > 150) & (bottom[..., 1] < 100))  # red text (antialiased)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(frame_u8=np.zeros((4, 4), np.float32)), r"\(H, W\) uint8"),
        (dict(frame_u8=np.zeros((4, 4, 3), np.uint8)), r"got shape \(4, 4, 3\)"),
        (dict(roadmap_mask=np.zeros((4, 5), bool)), r"roadmap_mask: expected shape \(4, 4\)"),
        (dict(style="dots"), "style: expected one of outline, fill"),
        (dict(opacity=1.5), r"opacity: expected a number in \[0, 1\]"),
        (dict(opacity="x"), "opacity"),
    ],
)
def test_overlay_bad_input(kwargs, match):
    args = dict(frame_u8=np.zeros((4, 4), np.uint8), roadmap_mask=np.zeros((4, 4), bool))
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        render_overlay(args.pop("frame_u8"), args.pop("roadmap_mask"), **args)


# ---------------------------------------------------------------- PNG export


def test_png_export_names_side_by_side_and_range(tmp_path):
    frames = _frames()
    run_a, run_b = _run(lost=[4], low=[3]), _run(method="static")
    paths = export_png_frames([run_a, run_b], frames, tmp_path / "png", style="fill",
                              opacity=1.0)
    assert [p.name for p in paths] == [f"frame_{i:04d}.png" for i in range(6)]
    assert sorted(p.name for p in (tmp_path / "png").iterdir()) == [p.name for p in paths]
    img = cv2.imread(str(paths[3]), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    assert img.shape == (48, 64 * 2 + 4, 3)
    left, right = img[:, :64], img[:, 68:]
    assert _colour_count(left, LOW_CONFIDENCE_COLOR) > 0 and _colour_count(right,
                                                                        ROADMAP_COLOR) > 0
    lost = cv2.imread(str(paths[4]))[:, :64, ::-1]
    assert _colour_count(lost, ROADMAP_COLOR) == 0 and _colour_count(lost, LOST_COLOR) > 0
    # a range keeps the sequence's indices in the names; nothing else is left beside it
    part = export_png_frames(run_a, frames, tmp_path / "part", frames_range=(2, 4))
    assert [p.name for p in part] == ["frame_0002.png", "frame_0003.png", "frame_0004.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part", "png"]


def test_png_export_is_atomic(tmp_path, monkeypatch):
    frames, run = _frames(), _run()
    calls = {"n": 0}
    real = exports.render_overlay

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError(28, "No space left on device")
        return real(*args, **kwargs)

    monkeypatch.setattr(exports, "render_overlay", failing)
    with pytest.raises(OutputError, match=r"out: cannot write \(disk full.*nothing was written"):
        export_png_frames(run, frames, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []  # no partial folder, no hidden sibling
    monkeypatch.setattr(exports, "render_overlay", real)
    # an earlier export is kept whole when the new one fails midway
    export_png_frames(run, frames, tmp_path / "out")
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    calls["n"] = 0
    monkeypatch.setattr(exports, "render_overlay", failing)
    with pytest.raises(OutputError):
        export_png_frames(run, frames, tmp_path / "out", overwrite=True, style="fill")
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_png_export_refuses_non_empty_folders(tmp_path):
    frames, run = _frames(), _run()
    out = tmp_path / "out"
    export_png_frames(run, frames, out)
    with pytest.raises(OutputError, match=r"out: out_dir exists and is not empty .*overwrite"):
        export_png_frames(run, frames, out)
    again = export_png_frames(run, frames, out, overwrite=True, frames_range=(0, 1))
    assert sorted(p.name for p in out.iterdir()) == [p.name for p in again]
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"not exported frames \(notes.txt\)"):
        export_png_frames(run, frames, out, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine"
    (tmp_path / "empty").mkdir()
    assert len(export_png_frames(run, frames, tmp_path / "empty")) == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "out"]  # no .old/.partial


# ---------------------------------------------------------------- MP4 export


@pytest.mark.parametrize("shape", [(48, 64), (47, 63)])
def test_mp4_reads_back(tmp_path, shape):
    h, w = shape
    frames, run = _frames(8, h, w), _run(8, h, w, lost=[5], low=[6])
    out = export_mp4([run, run], frames, tmp_path / "cine.mp4", fps=12.5)
    cap = cv2.VideoCapture(str(out))
    n = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        n += 1
        # odd sizes are padded with one black row/column (MPEG-4 needs even sizes)
        assert img.shape == (h + h % 2, 2 * w + 4 + (2 * w + 4) % 2, 3)
    assert n == 8 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(12.5)
    cap.release()
    assert [p.name for p in tmp_path.iterdir()] == ["cine.mp4"]


def test_mp4_errors_leave_nothing(tmp_path, monkeypatch):
    frames, run = _frames(), _run()
    with pytest.raises(OutputError, match=r"expected a \.mp4 file name"):
        export_mp4(run, frames, tmp_path / "cine.avi")
    with pytest.raises(InputError, match="fps"):
        export_mp4(run, frames, tmp_path / "cine.mp4", fps=0)
    monkeypatch.setattr(exports, "MP4_FOURCC", "zzzz")
    with pytest.raises(OutputError, match=r"cannot open its MPEG-4 .*--png"):
        export_mp4(run, frames, tmp_path / "cine.mp4")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: prepare_export(_run(t=5), _frames(t=6)),
         "the run has 5 frames of 64x48, the sequence 6 frames of 64x48"),
        (lambda: prepare_export(_run(h=40), _frames()), "frames of 64x40"),
        (lambda: prepare_export(_run(), _frames()[0]), r"expected a sequence of shape \(T, H"),
        (lambda: prepare_export([], _frames()), "at least one run"),
        (lambda: prepare_export(_run(), _frames(), frames_range=(4, 9)), "within 0-5"),
        (lambda: prepare_export(_run(), _frames(), style="dots"), "style"),
        (lambda: prepare_export(_run(), _frames(), window="bright"), "unknown preset"),
    ],
)
def test_export_bad_input(make, match):
    with pytest.raises(InputError, match=match):
        make()


# ---------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def phantom_runs(phantom_dir, tmp_path_factory):
    """``mrc compensate`` of the small phantom with mrc and static: (run, static) paths."""
    from mrc.cli import main as mrc_main

    folder = tmp_path_factory.mktemp("runs")
    paths = []
    for method in ("mrc", "static"):
        out = folder / f"{method}.npz"
        assert mrc_main(["compensate", str(phantom_dir), "--method", method,
                         "--out", str(out)]) == 0
        paths.append(out)
    return paths


def test_cli_export_round_trip(tmp_path, capsys, phantom_dir, phantom_runs):
    run, static = phantom_runs
    png, mp4 = tmp_path / "png", tmp_path / "cine.mp4"
    code = viewer_main(["export", str(run), str(phantom_dir), "--png", str(png), "--mp4",
                        str(mp4), "--side-by-side", str(static), "--window", "contrast",
                        "--style", "fill", "--opacity", "0.6", "--invert"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "wrote 40 PNG frames (40 frames, mrc | static, window " in out.out
    assert "wrote an MP4 cine" in out.out
    names = sorted(p.name for p in png.iterdir())
    assert names == [f"frame_{i:04d}.png" for i in range(40)]
    assert cv2.imread(str(png / names[20])).shape == (512, 1028, 3)
    cap = cv2.VideoCapture(str(mp4))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 40
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (1028, 512)
    cap.release()
    code = viewer_main(["export", str(run), str(phantom_dir), "--mp4", str(tmp_path / "r.mp4"),
                        "--frames", "20-29", "--window", "2000,4000", "--fps", "5"])
    assert code == 0 and "(10 frames, mrc, window 2000,4000)" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, code, match",
    [
        (["{run}", "{seq}"], 2, "nothing to write; give --png DIR and/or --mp4 FILE"),
        (["{run}", "{seq}", "--mp4", "{tmp}/c.avi"], 1, r"--mp4: expected a \.mp4 file name"),
        (["{run}", "{seq}", "--png", "{tmp}/no/such"], 1, "the parent .* does not exist"),
        (["{run}", "{seq}", "--png", "{seq}"], 1, "is the input"),
        (["{run}", "{tmp}/short.npy", "--png", "{tmp}/p"], 1,
         "the run has 40 frames of 512x512, the sequence 12 frames of 512x512"),
        (["{tmp}/missing.npz", "{seq}", "--png", "{tmp}/p"], 1, "run file not found"),
        (["{run}", "{seq}", "--png", "{tmp}/p", "--frames", "30-50"], 1,
         r"--frames: frame 40 is out of range for 40 frames \(0..39\)"),
        (["{run}", "{seq}", "--png", "{tmp}/p", "--frames", "1,5"], 1, "one range A-B"),
        (["{run}", "{seq}", "--png", "{tmp}/p", "--window", "x"], 2, "argument --window"),
        (["{run}", "{seq}", "--mp4", "{tmp}/c.mp4", "--fps", "0"], 2, "argument --fps"),
        (["{run}", "{seq}", "--png", "{tmp}/p", "--style", "dots"], 2, "argument --style"),
    ],
)
def test_cli_export_errors(tmp_path, capsys, phantom_dir, phantom_runs, argv, code, match):
    np.save(tmp_path / "short.npy", np.zeros((12, 512, 512), np.uint8))
    subs = {"{run}": str(phantom_runs[0]), "{seq}": str(phantom_dir), "{tmp}": str(tmp_path)}
    args = []
    for a in argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        args.append(a)
    if code == 2 and match.startswith("argument"):
        with pytest.raises(SystemExit) as exc:
            viewer_main(["export", *args])
        assert exc.value.code == 2
    else:
        assert viewer_main(["export", *args]) == code
    err = capsys.readouterr().err
    assert err.count("\n") <= 8 and err.strip().splitlines()[-1].startswith(
        ("mrc-viewer: error:", "mrc-viewer export: error:"))
    assert "Traceback" not in err
    assert re.search(match, err), err
    assert not (tmp_path / "p").exists()
