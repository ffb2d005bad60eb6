"""Tests of mrc.experiments (suite and report): the paper's experiments end to end."""

from __future__ import annotations

import argparse
import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from mrc.cli.suite import add_suite_parser
from mrc.errors import InputError
from mrc.experiments.report import (
    BEGIN_MARKER,
    END_MARKER,
    read_scores,
    render_markdown,
    write_reports,
)
from mrc.experiments.suite import (
    SequenceInfo,
    SuiteResult,
    VariantResult,
    confidence_labels,
    discover_folders,
    parse_seeds,
    parse_stress,
    phantom_specs,
    run_evaluations,
    run_suite,
    stress_specs,
)
from mrc.methods import ABLATION, VARIANTS, parse_labels

N_FRAMES = 24
N_CONTRAST = 10
CROP = slice(230, None)  # rows below the diaphragm dome: CRD must refuse


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mrc")
    add_suite_parser(parser.add_subparsers(dest="command", required=True))
    return parser


@pytest.fixture(scope="module")
def crop_dir(tmp_path_factory) -> Path:
    """A phantom folder cropped below the diaphragm (CRD has nothing to track)."""
    from mrc.phantom import make_phantom, write_phantom

    ph = make_phantom(seed=1, n_frames=N_FRAMES, n_contrast=N_CONTRAST)
    crop = dataclasses.replace(
        ph,
        frames=ph.frames[:, CROP],
        reference_mask=ph.reference_mask[CROP],
        fov_mask=ph.fov_mask[CROP],
        true_masks=ph.true_masks[:, CROP],
        true_displacement=ph.true_displacement[:, CROP],
    )
    return write_phantom(crop, tmp_path_factory.mktemp("suite") / "below-dome")


@pytest.fixture(scope="module")
def suite(crop_dir) -> SuiteResult:
    """static and crd plus the ablation rows on a phantom seed and the cropped folder."""
    specs = [*phantom_specs([0], [], n_frames=N_FRAMES, n_contrast=N_CONTRAST),
             *discover_folders([crop_dir])]
    return run_suite(specs, ["static", "crd"], jobs=1, progress=False)


@pytest.fixture(scope="module")
def reports(suite, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reports")
    write_reports(suite, out, command="mrc evaluate-suite (test)", machine="test machine")
    return out


def test_suite_runs_every_row_on_every_sequence(suite):
    assert [s.name for s in suite.sequences] == ["syn-0", "below-dome"]
    assert suite.labels == ("static", "crd", "mrc", "mrc-nogof", "dense", "dense-nogof")
    assert len(suite.results) == 2 * 6
    for res in suite.results:
        if res.ok:
            assert len(res.frames) == N_FRAMES - N_CONTRAST
            assert res.md.shape == res.r.shape == res.pred_s.shape == res.frames.shape
            assert np.all((res.r >= 0) & (res.r <= 1))
    refused = suite.get("below-dome", "crd")
    assert refused.status == "refused"
    assert "CRD needs the diaphragm" in refused.reason
    assert suite.get("syn-0", "crd").ok
    # compensation beats the static roadmap on the phantom
    assert np.nanmean(suite.get("syn-0", "mrc").md) < np.nanmean(suite.get("syn-0", "static").md)


def test_reports_write_every_file(reports):
    expected = [
        "RESULTS.md", "figures/md_boxplot.png", "figures/r_boxplot.png",
        *(f"results/{n}" for n in (
            "sequences.csv", "runs.csv", "frames.csv", "lost_frames.csv", "md.csv", "r.csv",
            "learning_time.csv", "prediction_time.csv", "ablation.csv",
            "score_sheet_template.csv")),
    ]
    for name in expected:
        assert (reports / name).is_file(), name
    assert (reports / "figures/md_boxplot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(reports.rglob("*.tmp"))
    # The bytes: LF line ends in every table, as they have always been.
    for path in (reports / "results").glob("*.csv"):
        raw = path.read_bytes()
        assert raw.endswith(b"\n") and b"\r" not in raw, path.name
    assert (reports / "results/score_sheet_template.csv").read_bytes() == (
        b"sequence,method,reviewer,grade,comment\n" + b"".join(
            f"{s},{m},,,\n".encode() for s in ("syn-0", "below-dome")
            for m in ("static", "crd")))


def test_tables_have_the_right_rows_and_columns(reports):
    md = _read_csv(reports / "results/md.csv")
    assert [row["method"] for row in md] == ["static", "crd"]
    assert list(md[0]) == ["method", "syn-0", "below-dome", "overall mean", "overall median",
                           "sequences"]
    crd = md[1]
    assert crd["below-dome"] == "-"
    assert crd["sequences"] == "1/2"
    assert float(crd["syn-0"]) == pytest.approx(float(crd["overall mean"]))
    assert list(_read_csv(reports / "results/learning_time.csv")[0]) == [
        "method", "syn-0", "below-dome", "mean"]
    ablation = _read_csv(reports / "results/ablation.csv")
    assert [row["row"] for row in ablation] == [name for name, _ in ABLATION]
    assert all(row["sequences"] == "2" for row in ablation)
    runs = _read_csv(reports / "results/runs.csv")
    assert len(runs) == 12
    template = _read_csv(reports / "results/score_sheet_template.csv")
    assert [(r["sequence"], r["method"]) for r in template] == [
        ("syn-0", "static"), ("syn-0", "crd"), ("below-dome", "static"), ("below-dome", "crd")]
    assert all(r["grade"] == "" for r in template)

    text = (reports / "RESULTS.md").read_text()
    assert text.count(BEGIN_MARKER) == text.count(END_MARKER) == 1
    assert "mrc evaluate-suite (test)" in text and "test machine" in text
    md_table = text.split("### MD [mm]", 1)[1].split("###", 1)[0]
    assert "| method | syn-0 | below-dome | overall mean | overall median | sequences |" in md_table
    crd_line = next(line for line in md_table.splitlines() if line.startswith("| crd |"))
    assert crd_line.split("|")[3].strip() == "-"
    assert "`-` crd refused on below-dome: CRD needs the diaphragm" in text
    assert "| sparse with GOF (`mrc`) |" in text and "| dense without GOF (`dense-nogof`) |" in text
    assert "No grades yet" in text
    assert "1.086" in text  # the paper's numbers, labelled as such
    assert "These are the paper's numbers, not ours" in text


def test_score_sheet_merges_into_table_three(suite, tmp_path):
    sheet = tmp_path / "grades.csv"
    sheet.write_text(
        "sequence,method,reviewer,grade,comment\n"
        "syn-0,static,A,3,\n"
        "syn-0,static,B,4,drifts\n"
        "below-dome,static,A,2,\n"
        "syn-0,crd,A,1,\n"
        "below-dome,crd,A,,\n"  # unfilled rows of the template are skipped
    )
    scores = read_scores(sheet, ["syn-0", "below-dome"], ["static", "crd"])
    assert scores == {("syn-0", "static"): [3.0, 4.0], ("below-dome", "static"): [2.0],
                      ("syn-0", "crd"): [1.0]}
    write_reports(suite, tmp_path / "out", command="c", machine="m", scores=scores)
    table = {r["method"]: r for r in _read_csv(tmp_path / "out/results/table3_scores.csv")}
    assert float(table["static"]["syn-0"]) == pytest.approx(3.5)
    assert float(table["static"]["mean"]) == pytest.approx(2.75)
    assert table["crd"]["below-dome"] == "-"
    assert float(table["crd"]["mean"]) == pytest.approx(1.0)
    text = (tmp_path / "out/RESULTS.md").read_text()
    assert "| static | 3.50 | 2.00 | 2.75 |" in text


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("sequence,method,grade\nsyn-0,static,3\n", "lacks column\\(s\\) reviewer"),
        ("sequence,method,reviewer,grade\nsyn-0,static,A,7\n", "row 2: grade 7 is outside 0-5"),
        ("sequence,method,reviewer,grade\nsyn-0,static,A,good\n", "is not a number"),
        ("sequence,method,reviewer,grade\nsyn-9,static,A,3\n", "unknown sequence 'syn-9'"),
        ("sequence,method,reviewer,grade\nsyn-0,wssd,A,3\n", "unknown method 'wssd'"),
        ("sequence,method,reviewer,grade\nsyn-0,static,A,3\nsyn-0,static,A,4\n",
         "row 3: reviewer 'A' graded syn-0/static twice"),
    ],
)
def test_bad_score_sheets_are_one_line_errors(tmp_path, content, match):
    sheet = tmp_path / "grades.csv"
    sheet.write_text(content)
    with pytest.raises(InputError, match=match):
        read_scores(sheet, ["syn-0"], ["static"])


def test_missing_score_sheet(tmp_path):
    with pytest.raises(InputError, match=r"^path: score sheet .*none\.csv not found"):
        read_scores(tmp_path / "none.csv", ["syn-0"], ["static"])


def test_cli_with_two_jobs_matches_one_job(suite, crop_dir, tmp_path, capfd):
    out = tmp_path / "docs"
    args = _parser().parse_args([
        "evaluate-suite", str(crop_dir), "--seeds", "0", "--frames", str(N_FRAMES),
        "--contrast", str(N_CONTRAST), "--methods", "static,mrc", "--no-ablation",
        "--jobs", "2", "--out", str(out),
    ])
    assert args.func(args) == 0
    err = capfd.readouterr().err
    assert err.count(" static ") == 2 and err.count(" mrc ") == 2  # one line per seq x method
    assert "[2/2]" in err
    runs = {(r["sequence"], r["method"]): r for r in _read_csv(out / "results/runs.csv")}
    assert set(runs) == {(s, m) for s in ("below-dome", "syn-0") for m in ("static", "mrc")}
    # deterministic: the same numbers in worker processes as in-process
    for seq in ("syn-0", "below-dome"):
        one_job = suite.get(seq, "static")
        assert float(runs[(seq, "static")]["md_mean_mm"]) == pytest.approx(
            np.nanmean(one_job.md), rel=1e-5)
        assert float(runs[(seq, "mrc")]["r_mean"]) == pytest.approx(
            suite.get(seq, "mrc").r.mean(), rel=1e-5)
    assert not (out / "results/ablation.csv").exists()
    text = (out / "RESULTS.md").read_text()
    assert (f"mrc evaluate-suite {crop_dir} --seeds 0 --realistic-seeds none --methods "
            "static,mrc --frames 24 --contrast 10") in text
    assert "### Table VI: ablation" not in text


def test_rerun_keeps_the_hand_written_text(suite, tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text(f"# Results\n\nintro\n\n{BEGIN_MARKER}\nold tables\n{END_MARKER}\n\n"
                    "## Discussion\n\nwhy\n")
    write_reports(suite, tmp_path, command="c", machine="m")
    text = path.read_text()
    assert text.startswith("# Results\n\nintro\n\n" + BEGIN_MARKER)
    assert text.endswith(END_MARKER + "\n\n## Discussion\n\nwhy\n")
    assert "old tables" not in text and "### Table IV" in text


def test_lost_frames_count_r_zero_and_leave_md(tmp_path):
    frames = np.arange(10, 14)
    res = VariantResult(
        "s", "gpr", "ok", frames=frames, md=np.array([0.5, np.nan, 1.5, np.nan]),
        r=np.array([1.0, 0.0, 0.5, 0.0]), lost_frames=(11, 13), lost_reasons=("drift", "drift"),
        learning_time_s=1.0,
        pred_s=np.full(4, 0.01),
    )
    info = SequenceInfo("s", "synthetic", "test", (14, 8, 8), 4, 0.5, 0, tuple(range(10)), True)
    result = SuiteResult((info,), (res,), ("gpr",), False, 1.0, 1)
    text = render_markdown(result, command="c", machine="m")
    assert "| gpr | 1.000 | 1.000 | 1.000 | 1/1 |" in text  # MD over the 2 frames with a roadmap
    assert "| gpr | 0.375 |" in text  # R: lost frames count 0
    assert "| gpr | 2/4 |" in text
    assert "- gpr on s: frames 11, 13 (first reason: drift)" in text
    write_reports(result, tmp_path, command="c", machine="m")
    lost = _read_csv(tmp_path / "results/lost_frames.csv")
    assert [(r["method"], r["frame"], r["reason"]) for r in lost] == [
        ("gpr", "11", "drift"), ("gpr", "13", "drift")]


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: parse_labels("mrc,foo", known=VARIANTS), "^methods: unknown method 'foo'"),
        (lambda: parse_labels(" , ", known=VARIANTS), "^methods: expected one or more"),
        (lambda: parse_seeds("0-x", "seeds"), "^seeds: expected seeds as A-B"),
        (lambda: parse_seeds("4-1", "seeds"), "^seeds: range '4-1' ends before it starts"),
        (lambda: parse_seeds("-2", "realistic_seeds"), "^realistic_seeds: expected seeds"),
        (lambda: phantom_specs([0], [], size=300), "^size: expected 512 or 1024"),
        (lambda: phantom_specs([0], [], n_frames=10, n_contrast=10),
         r"^n_contrast: need 3 <= n_contrast < n_frames, got n_contrast=10 and n_frames=10"),
        (lambda: run_evaluations([], ["mrc"]), "^specs: no sequences to evaluate"),
        (lambda: run_evaluations(phantom_specs([0], []), ["mrc"], jobs=0), "^jobs: expected"),
    ],
)
def test_bad_arguments_are_one_line_errors(call, match):
    with pytest.raises(InputError, match=match):
        call()


def test_bad_folders(tmp_path):
    with pytest.raises(InputError, match=r"no sequence folder with truth\.npz"):
        discover_folders([tmp_path])
    with pytest.raises(InputError, match="not a folder"):
        discover_folders([tmp_path / "missing"])


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--methods", "mrc,bogus"], "^--methods: unknown method 'bogus'"),
        (["--seeds", "a-b"], "^--seeds: expected seeds"),
        (["--seeds", "none", "--realistic-seeds", "none"], "^no sequences to evaluate"),
        (["--jobs", "0"], "^--jobs: expected a positive int"),
        (["--frames", "10", "--contrast", "10"], "^--contrast: need 3 <= n_contrast < n_frames"),
        (["--scores", "missing.csv"], "^--scores: score sheet missing.csv not found"),
    ],
)
def test_cli_rejects_bad_arguments_before_running(tmp_path, argv, match):
    args = _parser().parse_args(["evaluate-suite", "--out", str(tmp_path), *argv])
    with pytest.raises(InputError, match=match):
        args.func(args)
    assert not list(tmp_path.iterdir())


def test_cli_rejects_an_empty_folder(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    args = _parser().parse_args(["evaluate-suite", str(empty), "--out", str(tmp_path / "o")])
    with pytest.raises(InputError, match="empty: no sequence folder"):
        args.func(args)


def test_cli_checks_the_output_folder_before_running(tmp_path):
    from mrc.io.paths import OutputError

    afile = tmp_path / "afile"
    afile.write_text("x")
    args = _parser().parse_args(["evaluate-suite", "--out", str(afile), "--seeds", "bogus"])
    with pytest.raises(OutputError, match="--out exists and is not a folder"):
        args.func(args)
    args = _parser().parse_args(
        ["evaluate-suite", "--out", str(tmp_path / "no" / "such"), "--seeds", "bogus"])
    with pytest.raises(OutputError, match=r"does not exist; create it first .* for --out"):
        args.func(args)
    # The input folder itself is refused as --out (the run would write into its data).
    args = _parser().parse_args(["evaluate-suite", str(tmp_path), "--out", str(tmp_path)])
    with pytest.raises(OutputError, match="--out is the input"):
        args.func(args)
    assert afile.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


# --- the expected error and the failure cases (issue 10) ---------------------------------


def test_confidence_scores_rank_and_share():
    from mrc.experiments.report import confidence_scores

    md = np.array([0.1, 0.2, 0.4, 0.6, 1.2, 2.0, np.nan])
    flagged = np.array([False, True, False, False, True, False, True])
    perfect = confidence_scores(md, md * 1.5, flagged)
    assert perfect["frames"] == 6  # the frame without a roadmap is left out
    assert perfect["auroc"] == 1.0 and perfect["spearman"] == pytest.approx(1.0)
    assert perfect["under_expected"] == 1.0
    assert perfect["frames_md_gt_1mm"] == 2
    assert perfect["flagged_gt_1mm"] == 0.5 and perfect["flagged_lt_0.3mm"] == 0.5
    backwards = confidence_scores(md, 3.0 - md, flagged)
    assert backwards["auroc"] == 0.0 and backwards["spearman"] == pytest.approx(-1.0)
    assert backwards["under_expected"] == pytest.approx(5 / 6)
    # one class only, or a constant expected error: undefined, not a number
    none_big = confidence_scores(md[:3], md[:3], flagged[:3])
    assert np.isnan(none_big["auroc"]) and np.isnan(none_big["flagged_gt_1mm"])
    assert np.isnan(confidence_scores(md, np.ones_like(md), flagged)["spearman"])


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: parse_stress("shift,quake"), r"^stress: unknown failure case 'quake'"),
        (lambda: stress_specs(phantom_specs([0], []), ["shift"], severity=0),
         r"^stress_severity: expected a positive number, got 0"),
        (lambda: stress_specs(phantom_specs([0], []), ["shift"], severity=float("nan")),
         r"^stress_severity: expected a positive number"),
        (lambda: stress_specs(stress_specs(phantom_specs([0], []), ["shift"]), ["noise"]),
         r"^specs: syn-0\+shift is already a failure case"),
    ],
)
def test_bad_failure_cases_are_one_line_errors(call, match):
    with pytest.raises(InputError, match=match):
        call()


def test_failure_cases_refused_when_no_method_has_a_calibration(monkeypatch):
    import mrc.confidence

    monkeypatch.setattr(mrc.confidence, "load_calibration", lambda path=None: {})
    with pytest.raises(InputError, match=r"^stress: none of the methods \(static\) has an "):
        run_suite(phantom_specs([0], []), ["static"], stress="shift")


def test_failure_case_specs_and_labels():
    specs = stress_specs(phantom_specs([0], [1]), parse_stress("all"), severity=2)
    assert [s.name for s in specs] == [
        "syn-0+shift", "syn-0+noise", "syn-0+deeper",
        "real-1+shift", "real-1+noise", "real-1+deeper"]
    assert {s.severity for s in specs} == {2.0} and specs[3].realistic
    assert parse_stress("none") == () and parse_stress("deeper,deeper") == ("deeper",)
    # every method has a calibration: every row runs on the failure cases
    assert confidence_labels(["static", "mrc", "wssd", "mrc-robust", "dense"]) == (
        "static", "mrc", "wssd", "mrc-robust", "dense")


@pytest.fixture(scope="module")
def clean_suite() -> SuiteResult:
    specs = phantom_specs([0], [], n_frames=N_FRAMES, n_contrast=N_CONTRAST)
    return run_suite(specs, ["mrc", "static"], ablation=False, jobs=1, progress=False)


@pytest.fixture(scope="module")
def stress_suite() -> SuiteResult:
    specs = phantom_specs([0], [], n_frames=N_FRAMES, n_contrast=N_CONTRAST)
    return run_suite(specs, ["mrc", "static"], ablation=False, jobs=1, progress=False,
                     stress="shift,noise")


def test_failure_cases_run_apart_from_the_paper_tables(clean_suite, stress_suite):
    assert [s.name for s in stress_suite.sequences] == ["syn-0"]
    assert [s.name for s in stress_suite.stress_sequences] == ["syn-0+shift", "syn-0+noise"]
    assert stress_suite.stress_labels == ("mrc", "static")
    assert sorted((r.sequence, r.label) for r in stress_suite.stress_results) == [
        ("syn-0+noise", "mrc"), ("syn-0+noise", "static"), ("syn-0+shift", "mrc"),
        ("syn-0+shift", "static")]
    shift = stress_suite.stress_sequences[0]
    live = [i for i in range(N_FRAMES) if i not in shift.contrast_frames]
    assert shift.stress == "shift" and shift.base == "syn-0"
    assert shift.stressed_frames == tuple(live[len(live) // 2:])
    # the sequences as they are give the same results with and without the option
    for a, b in zip(clean_suite.results, stress_suite.results, strict=True):
        assert (a.sequence, a.label) == (b.sequence, b.label)
        np.testing.assert_array_equal(a.md, b.md)
        np.testing.assert_array_equal(a.expected_error, b.expected_error)
    # the expected error rises where the whole patient moved, and the alarm goes off
    clean = stress_suite.get("syn-0", "mrc")
    moved = stress_suite.get("syn-0+shift", "mrc")
    hit = np.isin(moved.frames, shift.stressed_frames)
    assert np.all(np.isfinite(clean.expected_error))
    assert np.all(moved.expected_error[hit] > clean.expected_error[hit])
    assert moved.expected_error[hit].mean() > clean.expected_error[hit].mean() + 0.25  # mm
    np.testing.assert_allclose(moved.expected_error[~hit], clean.expected_error[~hit])
    assert moved.low_confidence[hit].mean() > 0.5
    # the static roadmap's estimate (its shift around the vessels) sees the shift too
    static, static_moved = (stress_suite.get(n, "static") for n in ("syn-0", "syn-0+shift"))
    assert np.isfinite(static.expected_error).all()
    assert static_moved.expected_error[hit].mean() > static.expected_error[hit].mean()


def test_confidence_report(stress_suite, tmp_path):
    # the failure cases never reach the paper's tables; the confidence section grows
    without = dataclasses.replace(stress_suite, stress_sequences=(), stress_results=(),
                                  stress_labels=())
    plain = render_markdown(without, command="c", machine="m")
    text = render_markdown(stress_suite, command="c", machine="m")
    start = "### Expected error and low-confidence alarm"
    assert plain.split(start)[0] == text.split(start)[0]
    assert plain.split("### Table III")[1] == text.split("### Table III")[1]
    conf = text.split(start)[1].split("### Table III")[0]
    assert "syn-0+shift" not in plain and "`<sequence>+<case>`" in conf
    assert "| static | all |" in conf and "| static | all | n/a | n/a |" not in conf
    assert "| mrc | shift |" in conf and "| mrc | clean |" in conf
    assert "Per case" not in plain and "![Expected vs true error]" in plain
    write_reports(stress_suite, tmp_path, command="c", machine="m")
    rows = _read_csv(tmp_path / "results/confidence.csv")
    assert [(r["method"], r["case"]) for r in rows] == [
        ("mrc", "all"), ("static", "all"), ("mrc", "clean"), ("mrc", "shift"),
        ("mrc", "noise"), ("static", "clean"), ("static", "shift"), ("static", "noise")]
    assert rows[1]["auroc_md_gt_0.5mm"] != "-"  # the static roadmap has an expected error
    n_live = len(stress_suite.get("syn-0", "mrc").frames)
    n_hit = len(stress_suite.stress_sequences[0].stressed_frames)
    assert int(rows[2]["frames"]) == n_live - len(stress_suite.get("syn-0", "mrc").lost_frames)
    assert int(rows[0]["frames"]) + int(rows[0]["lost"]) == n_live + 2 * n_hit
    frames = _read_csv(tmp_path / "results/confidence_frames.csv")
    assert len(frames) == 6 * n_live and {r["method"] for r in frames} == {"mrc", "static"}
    assert sum(int(r["pooled"]) for r in frames) == 2 * (n_live + 2 * n_hit)
    shifted = [r for r in frames if r["case"] == "shift" and r["stressed"] == "1"]
    assert len(shifted) == 2 * n_hit and all(r["base"] == "syn-0" for r in shifted)
    png = tmp_path / "figures/confidence_calibration.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_expected_error_no_calibration_plot(suite, tmp_path):
    # every method has a calibration now; without an expected error (as for a method
    # without one) every confidence cell is n/a and there is no figure
    bare = dataclasses.replace(suite, results=tuple(
        dataclasses.replace(r, expected_error=np.full(r.expected_error.shape, np.nan))
        for r in suite.results))
    write_reports(bare, tmp_path, command="c", machine="m")
    text = (tmp_path / "RESULTS.md").read_text()
    assert "| crd | all | n/a | n/a |" in text and "Expected vs true error" not in text
    assert not (tmp_path / "figures/confidence_calibration.png").exists()
    assert not (tmp_path / "results/confidence_frames.csv").exists()


def test_cli_stress_option(tmp_path, capfd):
    out = tmp_path / "docs"
    args = _parser().parse_args([
        "evaluate-suite", "--seeds", "0", "--realistic-seeds", "none", "--frames",
        str(N_FRAMES), "--contrast", str(N_CONTRAST), "--methods", "mrc,static",
        "--no-ablation", "--jobs", "1", "--out", str(out), "--stress", "deeper",
        "--stress-severity", "1.5",
    ])
    assert args.func(args) == 0
    assert "+ 1 failure-case sequences" in capfd.readouterr().err
    text = (out / "RESULTS.md").read_text()
    assert "--stress deeper --stress-severity 1.5" in text
    assert "severity 1.5" in text and "| mrc | deeper |" in text
    bad = _parser().parse_args(["evaluate-suite", "--out", str(tmp_path), "--stress", "x"])
    with pytest.raises(InputError, match=r"^--stress: unknown failure case 'x'"):
        bad.func(bad)


def test_held_out_rows_leave_out_the_calibration_seeds(stress_suite, tmp_path):
    # syn-0 trained the shipped calibrations: no held-out row
    text = render_markdown(stress_suite, command="c", machine="m")
    assert "synthetic seeds 0-5" in text and "| mrc | held-out |" not in text
    # the same runs as if they came from seed 7 (never seen): held-out is everything
    as_seven = dataclasses.replace(
        stress_suite,
        sequences=tuple(dataclasses.replace(s, seed=7) for s in stress_suite.sequences),
        stress_sequences=tuple(dataclasses.replace(s, seed=7)
                               for s in stress_suite.stress_sequences))
    write_reports(as_seven, tmp_path, command="c", machine="m")
    rows = {(r["method"], r["case"]): r for r in _read_csv(tmp_path / "results/confidence.csv")}
    assert {k: v for k, v in rows[("mrc", "held-out")].items() if k != "case"} == {
        k: v for k, v in rows[("mrc", "all")].items() if k != "case"}
    # only the clean sequence held out: its live frames alone
    clean_only = dataclasses.replace(
        stress_suite,
        sequences=tuple(dataclasses.replace(s, seed=7) for s in stress_suite.sequences))
    write_reports(clean_only, tmp_path, command="c", machine="m")
    rows = {(r["method"], r["case"]): r for r in _read_csv(tmp_path / "results/confidence.csv")}
    assert rows[("mrc", "held-out")]["frames"] == rows[("mrc", "clean")]["frames"]
    assert "| mrc | held-out |" in (tmp_path / "RESULTS.md").read_text()


def test_beating_seeds_run_the_gated_method_on_their_r_waves():
    """beat-S rows: a beating phantom whose R-wave phase reaches the methods that use it
    (without it the gated library would be matched on the corners alone)."""
    from mrc.experiments.suite import _load, evaluate_sequence
    from mrc.phantom import make_phantom

    (spec,) = phantom_specs([], [], n_frames=30, n_contrast=12, beating_seeds=[1])
    assert spec.name == "beat-1" and spec.kind == "beating" and spec.heart_rate_bpm == 72.0
    data = _load(spec)
    truth = make_phantom(seed=1, n_frames=30, n_contrast=12, heart_rate_bpm=72.0)
    np.testing.assert_array_equal(data.cardiac_phase, truth.cardiac_phase)
    assert _load(phantom_specs([1], [], n_frames=30, n_contrast=12)[0]).cardiac_phase is None
    _, (gated, static) = evaluate_sequence(spec, ["gated", "static"], progress=False)
    assert gated.ok and not gated.lost_frames
    assert gated.md.mean() < 0.3 and gated.md.mean() < 0.25 * static.md.mean()
    assert "beating" in (
        add_suite_parser(argparse.ArgumentParser().add_subparsers()).format_help()
    )
