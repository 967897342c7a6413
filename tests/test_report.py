"""``aftc report``: figures from the real outputs of simulate, evaluate, replay and demo.

Each input is made here by the command that makes it (short runs), read back by its content,
drawn, and the page checked to embed every figure; bad inputs get one line and exit 2 (not
ours) or 1 (ours, but corrupt). The replay cases use the real logs of
``../shared/data/real-flight/`` and skip without them (as tests/test_replay.py).
"""

from __future__ import annotations

import io
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")
import matplotlib.image as mpimg  # noqa: E402

from aftc_companion.apps import cli  # noqa: E402
from aftc_companion.apps.replay import replay_again  # noqa: E402
from aftc_companion.research.figures import build_report, classify  # noqa: E402
from tests.mavlink_peers import free_udp_port  # noqa: E402
from tests.test_replay import LOGS_DIR  # noqa: E402

FAULT = "hard_over:2@1.5"
HOP_LOG = LOGS_DIR / "px4_cubeorange_hop.ulg"
HOP_HEALTHY_T_S = 2.9  # armed, airborne, settled (tests/test_replay.py)


def _cli(argv, capsys) -> tuple[int, str, str]:
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _png_ok(path: Path) -> None:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600, img.shape
    assert float(np.std(img[..., :3])) > 0.05  # something is drawn, not a blank page


def _page(out: Path) -> str:
    page = (out / "report.md").read_text(encoding="utf-8")
    embedded = re.findall(r"!\[[^\]]+\]\(([^)]+\.png)\)\n\n\*([^*\n]+)\*\n", page)  # each image, then its one-line caption
    assert embedded and all(caption.strip() for _, caption in embedded)
    assert sorted(f for f, _ in embedded) == sorted(p.name for p in out.glob("*.png"))
    return page


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    """A gust run (Fig. 5) with a CSV trace, and the PFTC and AFTC runs of one fault (npz)."""
    d = tmp_path_factory.mktemp("sim")
    for name, extra in (("gust", ["--gust", "0.01@1.5", "--trace", d / "gust.csv"]), ("pftc", ["--fault", FAULT, "--trace", d / "pftc.npz"]), ("aftc", ["--controller", "aftc", "--fault", FAULT, "--trace", d / "aftc.npz"])):
        assert cli.main([str(a) for a in ["simulate", "--duration", "3", "--json", d / f"{name}.json", *extra]]) == 0
    return d


def test_simulate_runs_give_fig5_and_the_pftc_aftc_comparison(sim_runs, tmp_path, capsys):
    d, out = sim_runs, tmp_path / "rep"
    code, stdout, err = _cli(["report", d / "gust.json", d / "gust.csv", d / "pftc.json", d / "pftc.npz", d / "aftc.json", d / "aftc.npz", "--out", out], capsys)
    assert code == 0, err
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["fig05_response_aftc.png", "fig05_response_gust.png", "fig05_response_pftc.png", "pftc_vs_aftc_aftc.png"]
    for p in out.glob("*.png"):
        _png_ok(p)
    page = _page(out)
    aftc = json.loads((d / "aftc.json").read_text(encoding="utf-8"))
    assert f"IAE {aftc['metrics']['iae_deg_s']:.3f} deg s" in page  # the document's numbers, in the caption
    assert "report.md: 4 figures" in stdout


def test_inputs_are_told_apart_by_content_not_name(sim_runs, tmp_path):
    d = tmp_path / "renamed"
    d.mkdir()
    shutil.copy(sim_runs / "aftc.json", d / "run.txt")
    shutil.copy(sim_runs / "aftc.npz", d / "run.bin")
    assert classify(d / "run.txt").kind == "simulate" and classify(d / "run.bin").kind == "trace"
    figs = build_report([d / "run.txt", d / "run.bin"], tmp_path / "rep", say=lambda s: None)
    assert [f.file for f in figs] == ["fig05_response_run.png"]
    assert "hard_over 2 deg at 1.5 s" in figs[0].caption


def test_a_trace_alone_is_drawn_without_times_and_says_so(sim_runs, tmp_path):
    (fig,) = build_report([sim_runs / "gust.csv"], tmp_path / "rep", say=lambda s: None)
    assert "no fault or decision time is marked" in fig.caption
    _png_ok(tmp_path / "rep" / fig.file)


@pytest.fixture
def bad_inputs(sim_runs, tmp_path):
    text = (sim_runs / "aftc.json").read_text(encoding="utf-8")
    (tmp_path / "cut.json").write_text(text[: len(text) // 2], encoding="utf-8")
    (tmp_path / "cut.npz").write_bytes((sim_runs / "aftc.npz").read_bytes()[:4000])
    (tmp_path / "foreign.json").write_text('{"hello": 1}\n', encoding="utf-8")
    (tmp_path / "notes.txt").write_text("just some notes\n", encoding="utf-8")
    (tmp_path / "harm.json").write_text('{"suite": "harm", "rows": []}\n', encoding="utf-8")
    doc = json.loads(text)
    del doc["faults"][0]["t_s"]
    (tmp_path / "broken.json").write_text(json.dumps(doc), encoding="utf-8")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    (tmp_path / "file").write_text("x", encoding="utf-8")
    shutil.copy(sim_runs / "aftc.json", tmp_path / "alone.json")
    return tmp_path


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["cut.json"], 1, "cut.json: corrupt JSON"),
        (["cut.npz"], 1, "cut.npz: corrupt trace (.npz)"),
        (["broken.json"], 1, "broken.json: corrupt aftc simulate document: missing 't_s'"),
        (["foreign.json"], 2, "foreign.json: not one of ours"),
        (["notes.txt"], 2, "notes.txt: not one of ours"),
        (["other.npz"], 2, "other.npz: not one of ours"),
        (["harm.json"], 2, "aftc report does not draw it"),
        (["missing.json"], 2, "missing.json: no such file or directory"),
        (["alone.json"], 2, "alone.json: an aftc simulate document without its trace"),
        (["."], 2, "not one of ours (an aftc demo --workdir holds"),
        (["alone.json", "--out", "file"], 2, "argument --out: file is not a directory"),
    ],
)
def test_bad_inputs_get_one_line_and_the_exit_code(bad_inputs, args, code, needle, capsys, monkeypatch):
    monkeypatch.chdir(bad_inputs)
    got, _, err = _cli(["report", *args] + ([] if "--out" in args else ["--out", "rep"]), capsys)
    assert got == code and needle in err and err.count("\n") == 1, err
    assert not (bad_inputs / "rep").exists()  # refused before any figure


def test_the_paper_suite_tables_and_rerun_figures(tmp_path):
    from aftc_companion.research.evaluate import AFTC_SCENARIOS, run_paper_suite

    doc = run_paper_suite(runs=1, settle_runs=1, workers=1, methods=("ours",), out=io.StringIO())
    path = tmp_path / "paper.json"
    path.write_text(json.dumps(doc, default=str), encoding="utf-8")
    said: list[str] = []
    figs = build_report([path], tmp_path / "rep", scenarios=("fig10a", "S5"), say=said.append)
    assert [f.file for f in figs] == ["tables5-6_paper.png", "table7_paper.png", "fig10_hard_over_paper.png", "fig13_sequential_paper.png"]
    assert any("re-running 2 scenarios" in s for s in said)
    for f in figs:
        _png_ok(tmp_path / "rep" / f.file)
    assert "re-run in process" in figs[2].caption and set(AFTC_SCENARIOS) >= {"fig10a", "S5"}
    hybrid = doc["summary"]["hybrid_accuracy_pct"]["ours"]["hard_over"]
    assert f"ours hard_over {hybrid:.1f} %" in figs[0].caption  # from the document
    none = build_report([path], tmp_path / "rep2", rerun=False, say=said.append)
    assert [f.file for f in none] == ["tables5-6_paper.png", "table7_paper.png"]
    assert "left out (`--no-rerun`)" in (tmp_path / "rep2" / "report.md").read_text(encoding="utf-8")


def test_a_holdout_suite_document_is_drawn(tmp_path):
    from aftc_companion.research.holdout import run_holdout_suite

    doc = run_holdout_suite(runs=1, workers=1, out=io.StringIO())
    path = tmp_path / "holdout.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    (fig,) = build_report([path], tmp_path / "rep", say=lambda s: None)
    assert fig.file == "holdout_holdout.png" and "false alarms on fault-free runs" in fig.caption
    _png_ok(tmp_path / "rep" / fig.file)


@pytest.mark.skipif(not HOP_LOG.is_file(), reason=f"the real logs are not at {LOGS_DIR}")
def test_a_replay_of_a_real_log_is_drawn_on_its_clock(tmp_path, capsys):
    rep = tmp_path / "hop.json"
    code, _, err = _cli(["replay", HOP_LOG, "--inject", f"stuck:hold@{HOP_HEALTHY_T_S}", "--to", "4", "--json", rep, "--quiet"], capsys)
    assert code == 0, err
    doc = json.loads(rep.read_text(encoding="utf-8"))
    assert doc["to_s"] == 4.0 and doc["detections"]
    again, series = replay_again(doc)
    assert [d["t_s"] for d in again["detections"]] == [d["t_s"] for d in doc["detections"]]
    assert series["time_s"][-1] <= 4.0 and np.isfinite(series["witness_pitch_rad"][-1])
    held = series["pitch_rad"][series["time_s"] > HOP_HEALTHY_T_S + 0.05]
    assert np.ptp(held) == 0.0  # the injected hold, as replayed
    code, stdout, err = _cli(["report", rep, "--out", tmp_path / "rep"], capsys)
    assert code == 0, err
    _png_ok(tmp_path / "rep" / "replay_hop.png")
    assert "the same detections as the document" in _page(tmp_path / "rep")


@pytest.mark.skipif(not HOP_LOG.is_file(), reason=f"the real logs are not at {LOGS_DIR}")
def test_a_replay_whose_log_is_gone_is_exit_1(tmp_path, capsys):
    log = tmp_path / "gone.ulg"
    shutil.copy(HOP_LOG, log)
    rep = tmp_path / "gone.json"
    assert _cli(["replay", log, "--to", "1", "--json", rep, "--quiet"], capsys)[0] == 0
    log.unlink()
    code, _, err = _cli(["report", rep, "--out", tmp_path / "rep"], capsys)
    assert code == 1 and "the replayed log is not there" in err and err.count("\n") == 1, err
    assert not (tmp_path / "rep").exists()  # refused before any figure


def test_a_demo_workdir_is_drawn_with_its_fault_and_decision(tmp_path, capsys):
    work = tmp_path / "demo"
    argv = ["demo", "--lockstep", "--quiet", "--duration", "2.5", "--fault", FAULT, "--workdir", work,
            "--gcs-port", free_udp_port(), "--gcs-local-port", "0", "--onboard-port", free_udp_port(), "--onboard-local-port", "0"]
    assert _cli(argv, capsys)[0] == 0
    code, _, err = _cli(["report", work / "summary.json", work, "--out", tmp_path / "rep"], capsys)  # the directory named twice: one input
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "rep").glob("*.png")) == ["demo_demo.png"]
    _png_ok(tmp_path / "rep" / "demo_demo.png")
    detection = json.loads((work / "summary.json").read_text(encoding="utf-8"))["detections"][0]
    assert f"first decision {detection['kind']} {1e3 * (detection['t_s'] - 1.5):.0f} ms after the onset" in _page(tmp_path / "rep")


def test_figures_are_the_same_bytes_each_time(sim_runs, tmp_path):
    a = build_report([sim_runs / "pftc.json", sim_runs / "pftc.npz"], tmp_path / "a", say=lambda s: None)
    b = build_report([sim_runs / "pftc.json", sim_runs / "pftc.npz"], tmp_path / "b", say=lambda s: None)
    assert [f.file for f in a] == [f.file for f in b]
    assert all((tmp_path / "a" / f.file).read_bytes() == (tmp_path / "b" / f.file).read_bytes() for f in a)


def test_optimize_curves_are_drawn_as_fig8b(tmp_path, capsys):
    """The convergence curves ``aftc optimize --out`` saved (docs/optimize/) as Fig. 8b; a curve
    whose lengths disagree is a corrupt input (exit 1)."""
    from aftc_companion.research.figures import CURVES_FORMAT

    curves = Path(__file__).parent.parent / "docs" / "optimize" / "paper_slow_varying" / "curves.json"
    (fig,) = build_report([curves], tmp_path / "rep", say=lambda s: None)
    assert fig.file == "fig08b_convergence_curves.png" and "SSA" in fig.caption and "LSSA" in fig.caption
    _png_ok(tmp_path / "rep" / fig.file)
    doc = json.loads(curves.read_text(encoding="utf-8"))
    assert doc["format"] == CURVES_FORMAT
    doc["models"]["paper_slow_varying"]["ssa"][0]["evaluations"].pop()
    bad = tmp_path / "bad_curves.json"
    bad.write_text(json.dumps(doc), encoding="utf-8")
    code, _, err = _cli(["report", bad, "--out", tmp_path / "rep2"], capsys)
    assert code == 1 and "curves" in err and len(err.strip().splitlines()) == 1


def test_a_px4_imu_fault_of_each_kind_is_drawn_with_true_and_estimated_attitude_and_each_imu(tmp_path, capsys):
    """`aftc report` on px4 runs with an IMU fault of each kind: true against estimated attitude, the channel of every IMU,
    and what PX4's own rules made of it (computed from the run's imu_events, in the caption)."""
    faults = {
        "hard_over": ["imu0.gyro_y=hard_over:20@1"],
        "stuck": ["imu0.gyro_x=stuck:hold@1", "imu0.gyro_y=stuck:hold@1", "imu0.gyro_z=stuck:hold@1"],
        "slow_varying": ["imu0.gyro_y=slow_varying:1.5@1"],
        "outlier": ["imu1.gyro_x=outlier:200@1"],
        "noise": ["imu0.accel_y=noise:20@1"],
        "drift": ["imu0.gyro_z=drift:5@1"],
        "accel_bias": ["imu0.accel_x=hard_over:0.5@1"],
    }
    runs = []
    for name, fs in faults.items():
        args = ["simulate", "--profile", "px4", "--imus", "3", "--duration", "2", "--json", tmp_path / f"{name}.json", "--trace", tmp_path / f"{name}.npz"]
        assert cli.main([str(a) for a in args + [x for f in fs for x in ("--fault", f)]]) == 0
        runs += [tmp_path / f"{name}.json", tmp_path / f"{name}.npz"]
    out = tmp_path / "rep"
    code, stdout, err = _cli(["report", *runs, "--out", out], capsys)
    assert code == 0, err
    for name in faults:
        _png_ok(out / f"imu_fault_{name}.png")
    page = _page(out)
    assert "the true and the estimated pitch, and gyro_y of each IMU" in page and "the true and the estimated yaw, and gyro_z" in page
    assert "PX4 failover of gyro IMU 0 at 1.14" in page  # the stuck IMU dropped by the DataValidator
    assert page.count("PX4's rules (DataValidator, EKF2 selector) saw nothing") >= 4
