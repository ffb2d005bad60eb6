"""A ``dicomweb:`` series as a study case, from a real PACS.

Debian's Orthanc with its DICOMweb plugin on 127.0.0.1 (``tests/_orthanc.py``, as the PACS
tests start it), skipped with the reason when it is not installed ('make pacs' as root).
"""

from __future__ import annotations

from mrc.cli import main
from mrc.io.runs import load_run
from mrc.study.store import Study
from tests.conftest import XA_CATHETER, require_shared_data


def test_a_dicomweb_series_is_a_case_prepared_and_shown_from_the_pacs(orthanc_xa, tmp_path,
                                                                       monkeypatch, capsys):
    from mrc.io import load_sequence
    from mrc.pacs import find_series

    monkeypatch.setenv("MRC_DICOMWEB_CACHE", str(tmp_path / "cache"))
    (series,) = find_series(orthanc_xa.dicomweb)
    st = tmp_path / "st"
    assert main(["study", "create", str(st), "--method", "static,wssd"]) == 0
    assert main(["study", "add", str(st), series.spec, "--reader", "dr a"]) == 0
    out = capsys.readouterr().out
    assert "1 cases added" in out
    assert "prepared 1 cases: 2 run files, 0 refused, 0 failed" in out, out
    disk = load_sequence(require_shared_data(*XA_CATHETER))
    with Study.open(st) as study:
        (case,) = {r["case"] for r in study.renditions()}
        assert case.startswith("dicomweb/") and series.address.study_uid not in case
        renditions = study.renditions("ok")
        assert {r["method"] for r in renditions} == {"static", "wssd"}
        assert {r["source"] for r in renditions} == {series.spec}
        for r in renditions:
            run, _ = load_run(study.run_path(r["run_file"]))
            assert run.method == r["method"] and run.masks.shape == disk.frames.shape
        items = study.reader_items("dr a")  # one method per showing: two showings
        assert len(items) == 2 and {i.source for i in items} == {series.spec}
    # the reader's page draws the showing on the frames fetched from the PACS
    from mrc_viewer.study.render import ShowingFrames

    (panel,) = items[0].panels
    shown = ShowingFrames(items[0].source, items[0].pixel_mm, [(panel.label, panel.run_file)])
    assert shown.n_frames == disk.frames.shape[0]
    assert shown.render(3).shape[:2] == disk.frames.shape[1:]
    # the same series again is the same case: nothing added, nothing prepared
    assert main(["study", "add", str(st), series.spec]) == 0
    assert "0 cases added (1 there already)" in capsys.readouterr().out
