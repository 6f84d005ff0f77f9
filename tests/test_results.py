"""Results files and df3-report: the scoring resolution is stated, and Table II holds both readings and the λ_nce
row."""

import json

from df3.eval.results import report_tables, write_results


def _run(fusion: str, miou: float, shortcut: bool | None = None, nce: float = 0.5) -> dict:
    cfg = {"fusion": {"name": fusion, **({} if shortcut is None else {"shortcut": shortcut})},
           "loss": {"lambda_nce": nce}}
    return {"config": cfg, "rows": [{"method": "df3", "horizon": "short", "miou": miou, "mo_miou": miou / 2}]}


def test_table2_has_a_row_per_fusion_shortcut_and_nce_weight():
    runs = [_run("warp_xcorr", 70.0, True), _run("concat", 60.0), _run("warp_xcorr", 65.0, True, nce=0.0),
            _run("concat", 50.0, False), _run("warp_xcorr", 66.0, False)]
    header, body = report_tables(runs)["table2_fusion"]
    assert header == ["fusion mode", "f_T shortcut", "λ_nce", "mIoU", "MO-mIoU", "runs", "half-range mIoU / MO"]
    assert [r[:4] for r in body] == [["concat", "yes", "0.5", 60.0], ["warp_xcorr", "yes", "0.5", 70.0],
                                     ["warp_xcorr", "yes", "0", 65.0], ["concat", "no", "0.5", 50.0],
                                     ["warp_xcorr", "no", "0.5", 66.0]]


def test_results_say_at_which_resolution_they_were_scored(tmp_path):
    rows = [{"method": "oracle", "horizon": "short", "miou": 50.0, "mo_miou": 40.0, "label_size": [1024, 2048]}]
    write_results(tmp_path / "native", rows, {"data": {"score_at": "native"}})
    assert json.loads((tmp_path / "native" / "results.json").read_text())["scoring"] == {
        "score_at": "native", "label_size": [[1024, 2048]]}
    assert "Scored at 1024×2048: the labels' native resolution" in (tmp_path / "native" / "results.md").read_text()
    rows = [{**rows[0], "label_size": [768, 1536]}]
    write_results(tmp_path / "model", rows, {"forecasting": {"data": {"score_at": "model"}}})  # a demo's configs
    assert "Scored at 768×1536: the model's input resolution" in (tmp_path / "model" / "results.md").read_text()


def test_a_row_run_under_several_seeds_is_averaged_and_shows_its_spread():
    runs = [_run("warp_xcorr", 70.0), _run("warp_xcorr", 66.0), _run("warp_xcorr", 68.0), _run("concat", 60.0),
            _run("warp_xcorr", 64.0), _run("warp_xcorr", 62.0, nce=0.0)]
    for r, radii in zip(runs, ([1, 2, 4, 8], [1, 2, 4, 8], [1, 2, 4, 8], None, [1, 2], [1, 2, 4, 8])):
        if radii:
            r["config"]["fusion"]["radii"] = radii
    body = report_tables(runs)["table2_fusion"][1]
    assert body[0] == ["concat", "yes", "0.5", 60.0, 30.0, 1, "–"]
    assert body[1] == ["warp_xcorr", "yes", "0.5", 68.0, 34.0, 3, "± 2.0 / ± 1.0"]
    assert body[2][:4] == ["warp_xcorr", "yes", "0", 62.0] and len(body) == 3  # r={1, 2} is Table III's, not II's
    # each table varies one thing: Table III holds the radius sets at the default loss (not the λ_nce=0 run)
    assert report_tables(runs)["table3_radius"][1] == [["warp_xcorr", "r={1, 2}", 64.0, 32.0, 1, "–"],
                                                       ["warp_xcorr", "r={1, 2, 4, 8}", 68.0, 34.0, 3, "± 2.0 / ± 1.0"]]
    # a sweep run at λ_nce = 0 (the demo's recipe, make tables) is Table III at λ_nce = 0, and the prior is its own row
    demo = [_run("warp_xcorr", 60.0, nce=0.0), _run("warp_xcorr", 58.0, nce=0.0), _run("warp_xcorr", 61.0, nce=0.5)]
    demo[0]["config"]["fusion"]["radii"], demo[1]["config"]["fusion"]["radii"] = [1, 2, 4, 8], [1, 2]
    demo[0]["config"]["fusion"]["flow_from_xcorr"] = demo[1]["config"]["fusion"]["flow_from_xcorr"] = True
    label = "warp_xcorr + constant-velocity prior"
    assert [r[:3] for r in report_tables(demo)["table3_radius"][1]] == [[label, "r={1, 2}", 58.0],
                                                                      [label, "r={1, 2, 4, 8}", 60.0]]
    assert [r[:3] for r in report_tables(demo)["table2_fusion"][1]] == [["warp_xcorr", "yes", "0.5"],
                                                                      [label, "yes", "0"]]
    assert [r[1] for r in report_tables(demo)["table1_main"][1]] == [label, label, "warp_xcorr"]


def test_the_pixel_flow_prior_is_its_own_row_per_estimator():
    runs = [_run("warp_xcorr", 60.0, nce=0.0), _run("warp_xcorr", 63.0, nce=0.0), _run("warp_xcorr", 64.0, nce=0.0)]
    runs[1]["config"]["model"], runs[2]["config"]["model"] = {"pixel_flow": "dis"}, {"pixel_flow": "dis_fine"}
    assert [r[:4] for r in report_tables(runs)["table2_fusion"][1]] == [
        ["warp_xcorr", "yes", "0", 60.0], ["warp_xcorr + pixel-flow prior (dis)", "yes", "0", 63.0],
        ["warp_xcorr + pixel-flow prior (dis_fine)", "yes", "0", 64.0]]


def test_the_multitask_table_is_in_dino_foresights_column_order():
    dense = {"depth_delta1": 80.0, "depth_abs_rel": 0.1234, "normals_mean_angle": 20.0, "normals_within_11_25": 40.0}
    run = {"config": {"fusion": {"name": "warp_xcorr"}},
           "rows": [{"method": m, "horizon": h, "miou": 50.0, "mo_miou": 40.0, **dense}
                    for m in ("oracle", "copy_last", "df3") for h in ("short", "mid")]}
    header, body = report_tables([run, _run("concat", 60.0)])["multitask"]  # a run without depth: not in it
    assert header[:8] == ["method", "fusion", "short mIoU", "short MO-mIoU", "short δ1", "short AbsRel",
                          "short normals m (°)", "short normals 11.25°"] and header[8] == "mid mIoU"
    assert len(body) == 3 and body[2][:6] == ["DF³", "warp_xcorr", "50.0", "40.0", "80.0", "0.123"]
