"""A newcomer's first hour (issue 36): help without `<bool>`, output that fits where it goes
(terminal, pipe, log), progress off a TTY, K = 5 = K = 1 marks and footnotes, `fd synth`'s
size and time up front, and every error hint."""

from __future__ import annotations

import io
import json
import shutil
import types
from pathlib import Path

import numpy as np
import pytest
import tiny
from rich.console import Console
from toyworld import make_toy_workspace

from baselines.constant import Baseline, write_baselines
from fd.cli import app
from fd.commands.scoring import print_summary
from pipeline.classes import KS
from pipeline.errors import FdInputError
from pipeline.evaluate import evaluate_workspace
from pipeline.simdet import write_simdet

TOY = {"frames": 4, "cars": 3, "pedestrians": 1, "extent_m": 8}


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    """Simulated detections and three baselines (cv and cp: one hypothesis; cv-multi: 5)."""
    w = make_toy_workspace(tmp_path_factory.mktemp("newcomer") / "ws", **TOY)
    write_simdet(w)
    write_baselines(w, "simdet", [Baseline.CV, Baseline.CV_MULTI, Baseline.CP])
    return w


@pytest.fixture(scope="module")
def result(toy):
    return evaluate_workspace(toy, toy / "predictions", split=None, ks=KS, out=None)


# --- help ---------------------------------------------------------------------------------

def _commands(group=None, prefix=()):
    import typer.main

    group = group or typer.main.get_command(app)
    for name in group.list_commands(None):
        cmd = group.get_command(None, name)
        if hasattr(cmd, "list_commands"):
            yield from _commands(cmd, (*prefix, name))
        else:
            yield (*prefix, name)


def test_no_flag_help_shows_a_bool_type(capsys):
    """Every flag's help read `<bool>` (typer's default metavar); a flag takes no value."""
    cmds = list(_commands())
    assert ("experiment", "status") in cmds and ("synth",) in cmds and len(cmds) >= 15
    for cmd in [(), *cmds]:
        assert tiny.exit_code([*cmd, "--help"]) == 0
        out = capsys.readouterr().out
        assert "--help" in out and "<bool>" not in out, cmd


# --- tables where they go -------------------------------------------------------------------

def test_evaluate_summary_to_a_pipe_is_whole_markdown(result):
    buf = io.StringIO()
    print_summary(result, Console(file=buf, width=80, force_terminal=False))
    lines = buf.getvalue().splitlines()
    rows = [ln for ln in lines if ln.startswith("| simdet+")]
    assert len(rows) == 12 and all(ln.endswith("|") and len(ln) > 80 for ln in rows)
    assert all(ln.count("|") == 15 for ln in rows)  # 14 columns, never wrapped at 80
    # K = 5 of a one-hypothesis method is marked; cv-multi's is not
    assert "| simdet+cv | car | 5‡ |" in buf.getvalue()
    assert "| simdet+cv-multi | car | 5 |" in buf.getvalue()
    text = buf.getvalue()
    assert "‡ one hypothesis per detection" in text and "mAP_det: the mean of" in text


@pytest.mark.parametrize("width", [80, 100, 140])
def test_evaluate_summary_fits_the_terminal(result, width):
    """On a terminal the table fits its width (was 140 characters in 100 columns): the
    columns split over tables that repeat method / class / K, no cell folded."""
    buf = io.StringIO()
    print_summary(result, Console(file=buf, width=width, force_terminal=True, color_system=None))
    text = buf.getvalue()
    tables = [ln for ln in text.splitlines() if ln.startswith("┏")]
    assert max(len(ln) for ln in text.splitlines()) <= width
    assert len(tables) == {80: 3, 100: 2, 140: 1}[width]
    for col in ("AP_det", "mAP_f", "AP_f nonlin", "FDE@60", "simdet+cv-multi", "pedestrian"):
        assert col in text  # whole words: nothing folded
    assert text.count("simdet+cv-multi") == 4 * len(tables)


def test_render_marks_single_hypothesis_methods_and_footnotes(toy, tmp_path):
    from reports.render import ReportFormat, ReportTable, report_table

    w = shutil.copytree(toy, tmp_path / "w")
    evaluate_workspace(w, w / "predictions", split=None, ks=KS, out=w / "eval")
    rec = json.loads((w / "eval" / "evaluate.json").read_text())["summary"]["methods"]
    assert {m: v["max_hypotheses"] for m, v in rec.items()} == {
        "simdet+cp": 1, "simdet+cv": 1, "simdet+cv-multi": 5}
    md = report_table(ReportTable.RESULTS, workspace=w, fmt=ReportFormat.MARKDOWN)
    assert "| simdet+cv†‡ |" in md and "| simdet+cv-multi† |" in md
    assert "‡ one hypothesis per detection: its K = 5 values repeat K = 1." in md
    assert "mAP_det: the mean of static / linear / non-linear AP_det" in md
    # the K=1 breakdown shows no K = 5: no mark
    bd = report_table(ReportTable.BREAKDOWN, workspace=w, k=1)
    assert "‡" not in bd


# --- progress --------------------------------------------------------------------------------

def test_progress_off_a_tty_is_lines_not_carriage_returns():
    from pipeline.progress import close_open_bars, progress_bar

    buf = io.StringIO()
    bar = progress_bar(total=1000, desc="epoch 1/1", unit="step", stream=buf)
    for i in range(1000):
        bar.set_postfix(loss=f"{1 / (i + 1):.3f}")  # as the trainers do every step
        bar.update(1)
    bar.close()
    text = buf.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert 1 <= len(lines) <= 3 and "1000/1000" in lines[-1]  # start, maybe one, the end
    # an error mid-epoch: the open bar's line is ended before the message
    buf2 = io.StringIO()
    open_bar = progress_bar(total=10, desc="infer", unit="frame", stream=buf2)
    open_bar.update(3)
    close_open_bars()
    assert buf2.getvalue().endswith("\n") and "3/10" in buf2.getvalue()
    assert progress_bar(total=5, desc="x", unit="y", disable=True).disable


# --- fd synth: size and time up front --------------------------------------------------------

def test_synth_estimate_hand_case():
    from pipeline.synth.config import LidarParams, SynthConfig, estimate

    e = estimate(SynthConfig(scenes=2, duration_s=1.0), workers=2)
    # 3 keyframes → 21 sweeps per scene; 32 000 rays × 512 KiB / 32 000 + 3 KiB per sweep
    assert e.sweeps == 42 and e.bytes == 42 * (512 * 1024 + 3 * 1024)
    assert e.seconds == pytest.approx(42 * 0.012 / 2)
    half = estimate(SynthConfig(scenes=2, duration_s=1.0,
                                lidar=LidarParams(beams=16, azimuth_steps=1000)))
    assert half.bytes == 42 * (256 * 1024 + 3 * 1024)


def test_synth_dry_run_prints_size_and_time_writes_nothing(tmp_path, capsys):
    out = tmp_path / "data" / "synth"
    assert tiny.exit_code(["synth", "--out", str(out), "--dry-run"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("fd synth: 20 scenes × 20 s = 8020 sweeps, about 3.9 GiB to ")
    assert "free there" in line and "idle core" in line
    assert not (tmp_path / "data").exists()
    assert tiny.exit_code(["synth", "--dry-run", "--scenes", "3", "--duration-s", "4"]) == 0
    assert "3 scenes × 4 s = 243 sweeps, about 122 MiB" in capsys.readouterr().out


# --- error hints -----------------------------------------------------------------------------

def test_evaluate_before_baselines_names_the_commands(toy, tmp_path, capsys):
    assert tiny.exit_code(["evaluate", "--data", str(toy), "--predictions", str(tmp_path / "nope"),
                 "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "predictions not found" in err
    assert "fd run-baselines" in err and "fd infer" in err and not (tmp_path / "e").exists()


def test_unknown_detections_list_what_exists(toy, tmp_path, capsys):
    from pipeline.workspace import resolve_table

    with pytest.raises(FdInputError, match=r"'simdett' not found .*detections in .*: simdet$"):
        resolve_table(toy, "detections", "simdett")
    with pytest.raises(FdInputError, match=r"no tracks in .* yet: `fd track` writes them"):
        resolve_table(toy, "tracks", "simdet-track")
    assert tiny.exit_code(["run-baselines", "--data", str(toy), "--detections", "simdett",
                 "--out", str(tmp_path / "p.parquet")]) == 2
    assert "detections in" in capsys.readouterr().err


def test_query_names_the_statement_it_refuses(toy, capsys):
    assert tiny.exit_code(["query", "-w", str(toy), "INSTALL httpfs"]) == 2
    err = capsys.readouterr().err
    assert "got INSTALL" in err and "LOAD" not in err  # DuckDB types it LOAD


def test_prepare_warns_about_scenes_in_no_split():
    from pipeline.prepare.config import PrepareConfig, resolve_scenes

    nusc = types.SimpleNamespace(scene=[{"name": "a"}, {"name": "b"}, {"name": "c"}])
    cfg = PrepareConfig(Path("d"), "v1.0-synth", Path("w"))
    _, label, warnings = resolve_scenes(nusc, {}, cfg)
    assert label == {"a": "", "b": "", "c": ""}
    assert warnings == [("3 of 3 scene(s) are in no split (no v1.0-synth/splits.json in the "
                         "dataroot): their samples get split '' and `--split train` / `val` "
                         "will find none; write splits.json as {\"train\": [scene names], "
                         "\"val\": [...]}")]
    _, label, warnings = resolve_scenes(nusc, {"train": ["a", "b"], "val": ["c"]}, cfg)
    assert label == {"a": "train", "b": "train", "c": "val"} and warnings == []
    _, _, warnings = resolve_scenes(nusc, {"train": ["a"]}, cfg)
    assert warnings[0].startswith("2 of 3 scene(s) are in no split (v1.0-synth/splits.json "
                                  "does not list them)")


def test_import_prints_a_sentence_not_a_dict(toy, tmp_path, capsys):
    sub = tmp_path / "sub.json"
    assert tiny.exit_code(["export", "--data", str(toy), "--predictions",
                 str(toy / "detections" / "simdet.parquet"), "--split", "train",
                 "--out", str(sub)]) == 0
    doc = json.loads(sub.read_text())
    first = next(iter(doc["results"]))
    doc["results"][first].append(dict(doc["results"][first][0], detection_name="bus"))
    sub.write_text(json.dumps(doc))
    w = shutil.copytree(toy, tmp_path / "w")
    capsys.readouterr()
    assert tiny.exit_code(["import", str(sub), "--format", "nuscenes-json", "--method", "mine",
                 "--data", str(w)]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "{" not in out and out.startswith("imported 4 samples, ")
    assert "(skipped boxes of other classes: 1 bus)" in out


# --- plots -----------------------------------------------------------------------------------

def test_pr_plot_twelve_methods_distinct_styles_legend_clear_of_axes():
    from reports.plots import RECALLS, SUBCLASS_PANELS, method_styles, pr_figure

    styles = method_styles(12)
    assert len(set(styles)) == 12 and styles[0] != styles[10]
    names = [f"method-{i}" for i in range(12)]
    curves = {(m, s): np.clip(1 - RECALLS * (0.5 + i / 12), 0, 1)
              for i, m in enumerate(names) for s in SUBCLASS_PANELS}
    fig = pr_figure(curves, names, {"all": 10}, "title")
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    legend = fig.legends[0].get_window_extent(r)
    assert len(fig.legends[0].get_texts()) == 12
    assert not any(ax.get_tightbbox(r).overlaps(legend) for ax in fig.axes)
    colours = {(ln.get_color(), ln.get_linestyle()) for ln in fig.axes[0].get_lines()[:12]}
    assert len(colours) == 12


def test_own_detector_round_trip_gives_identical_metrics(toy, tmp_path):
    """README "Your own detector": fd's detections exported as a nuScenes submission and
    imported under another name score exactly as the originals (AP, ADE, … to the last bit)."""
    import pyarrow.compute as pc

    w = shutil.copytree(toy, tmp_path / "w")
    sub = tmp_path / "mine.json"
    assert tiny.exit_code(["export", "--data", str(w), "--predictions", str(w / "detections" / "simdet.parquet"),
                 "--split", "train", "--out", str(sub)]) == 0
    assert tiny.exit_code(["import", str(sub), "--format", "nuscenes-json", "--method", "mine",
                 "--data", str(w)]) == 0
    write_baselines(w, "mine", [Baseline.CV])
    res = evaluate_workspace(w, w / "predictions", split=None, ks=(1,), out=None)

    def values(method):
        t = res.metrics.filter(pc.equal(res.metrics["method"], method))
        return sorted((r["class"], r["subclass"], r["metric"], r["threshold_m"] or -1,
                       r["value"]) for r in t.to_pylist())

    a, b = values("simdet+cv"), values("mine+cv")
    assert len(a) > 100 and a == b


def test_train_on_a_val_only_workspace_says_how_to_prepare_train(tmp_path, capsys):
    w = make_toy_workspace(tmp_path / "valonly", split="val", **TOY)
    rec = json.loads((w / "prepare.json").read_text())
    rec["config"] = dict(rec.get("config", {}), split="val", dataroot="/data/nuscenes",
                         version="v1.0-trainval")
    (w / "prepare.json").write_text(json.dumps(rec))
    for cfg in ("detector", "trajectron"):
        assert tiny.exit_code(["train", "--data", str(w), "--out", str(tmp_path / f"run-{cfg}"),
                     "--config", cfg, "--max-steps", "1"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert f"split 'train' has no samples in {w} (splits: val): it was prepared with " \
               "--split val; prepare every split into it: `fd prepare --dataroot " \
               f"/data/nuscenes --version v1.0-trainval --out {w} --overwrite` (no --split)" in err
        assert not (tmp_path / f"run-{cfg}").exists()


def test_infer_with_a_workspace_as_run_says_which_is_which(toy, tmp_path, capsys):
    assert tiny.exit_code(["infer", "--run", str(toy), "--data", str(toy), "--split", "train",
                 "--out", str(tmp_path / "d.parquet")]) == 2
    err = capsys.readouterr().err
    assert "is a workspace (it holds prepare.json), not a training run folder" in err
    assert f"fd train --data {toy} --out runs/NAME" in err and "--out " + str(toy) + "`" not in err


def test_experiment_status_of_a_missing_folder_is_an_error(tmp_path, capsys):
    assert tiny.exit_code(["experiment", "status", str(Path(__file__).parents[1] / "experiments" /
                                             "table2.toml"), "--out", str(tmp_path / "TYPO")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "experiment folder not found" in err
    assert "fd experiment run" in err and not (tmp_path / "TYPO").exists()


def test_experiment_status_to_a_pipe_keeps_whole_names(tmp_path, capsys):
    (tmp_path / "E").mkdir()
    toml = Path(__file__).parents[1] / "experiments" / "table2.toml"
    assert tiny.exit_code(["experiment", "status", str(toml), "--out", str(tmp_path / "E")]) == 0
    out = capsys.readouterr().out
    assert "| futuredet-paper | variant |" in out and "| voxel-map | variant |" in out
    assert "…" not in out  # was `futuredet-pa…` in a pipe


def test_demo_summary_to_a_pipe_is_never_wrapped():
    from fd.demo import DemoResult, print_summary

    row = "| simdet+cp-static† | 0.38 | 0.63 | 0.48 | 0.76 | 0.37 | 0.64 | 66.3 | 0.0 | 0.0 | 22.1 |"
    res = DemoResult(out=Path("ws/demo"), outputs={"evaluate": Path("ws/demo/eval/metrics.parquet")},
                     seconds={"evaluate": 2.0}, breakdown="| Method | ADE@60 ↓ |\n" + row + "\n")
    buf = io.StringIO()
    print_summary(res, Console(file=buf, width=80, force_terminal=False))
    lines = buf.getvalue().splitlines()
    assert row in lines  # whole, though longer than 80
    assert "| evaluate | 2.0 | ws/demo/eval/metrics.parquet |" in lines
    assert any(ln.startswith("Query it: fd query -w ws/demo \"SELECT") and ln.endswith("'mean'\"")
               for ln in lines)
