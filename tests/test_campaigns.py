"""Campaigns: the Monte Carlo suite (Fig. 9) and the one executor (local pool, Dask).

A handful of runs each: the grids as read from the text, a run forked at its onset equal to
the same run flown from the start, the JSON's one row per run, and the same results in
process, on a pool of two and on a two-worker ``LocalCluster``.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from aftc_companion.apps.cli import main
from aftc_companion.core.diagnosis import DiagnoserConfig
from aftc_companion.research.closed_loop import run_aftc
from aftc_companion.research.jobs import CampaignError, model_files, run_jobs
from aftc_companion.io.models import load_models
from aftc_companion.research.montecarlo import GAINS, HARD_OVER_SIZES_DEG, _group, campaign_jobs, random_flight, run_group, run_monte_carlo

#: every 148th size: two biases (1.275, 2.74 deg) and two gains (0.90, 1.0467)
STRIDE = 148
LOCALHOST = "127.0.0.1"


def test_grids_hold_295_sizes_each_over_the_papers_ranges():
    assert len(HARD_OVER_SIZES_DEG) == 295 and len(GAINS) == 295
    assert HARD_OVER_SIZES_DEG[0] == 1.275 and HARD_OVER_SIZES_DEG[-1] == 4.98
    steps = np.diff(HARD_OVER_SIZES_DEG)
    assert np.allclose(steps[:144], 0.005) and np.allclose(steps[145:], 0.02)
    g = np.array(GAINS)
    assert np.all(((g >= 0.90) & (g <= 0.97)) | ((g >= 1.04) & (g <= 1.10)))
    assert {0.90, 0.97, 1.04, 1.10} <= set(GAINS) and len(set(GAINS)) == 295
    # 2 methods x 2 classes x 295 sizes x 5 seeds: the paper's 2950 runs per method
    jobs = campaign_jobs(("paper", "ours"), ("paper",), runs=5)
    assert sum(len(j[-1]) for j in jobs) == 2 * 2950
    assert sorted(s for j in jobs if j[:4] == ("paper", "paper", "hard_over", 0) for s in j[-1]) == sorted(HARD_OVER_SIZES_DEG)


def test_random_flights_are_seeded_put_faults_in_maneuvers_and_stay_off_other_suites_seeds():
    a, fa = random_flight("slow_varying", 2, 7, (0.95, 1.05))
    b, fb = random_flight("slow_varying", 2, 7, (0.95, 1.05))
    assert a == b and fa == fb
    steps = [r.t_s for r in a.reference[1:]]
    assert len(steps) == 3 and a.gusts
    assert all(any(0.0 <= f.t_s - t <= 0.2 for t in steps) for f in fa)
    seeds = {random_flight(k, rep, fl, (1.5,) if k == "hard_over" else (0.95,))[0].seed for k in ("hard_over", "slow_varying") for rep in range(5) for fl in range(30)}
    assert len(seeds) == 300 and min(seeds) >= 10_000 and max(seeds) < 900_000  # paper suite < 10**4, holdout >= 9e5


@pytest.mark.parametrize("method", ["paper", "ours"])
@pytest.mark.parametrize("setup", ["paper", "random"])
def test_a_run_forked_at_its_onset_equals_the_run_flown_from_the_start(method, setup):
    (job,) = [j for j in campaign_jobs((method,), (setup,), runs=1, stride=STRIDE) if j[2] == "slow_varying"]
    (rows,) = run_jobs(run_group, [job], 1)
    assert [r["size"] for r in rows] == list(job[-1])
    models = load_models(method)
    cfg, faults = _group(job)
    for row, fault in zip(rows, faults, strict=True):
        fresh = run_aftc(cfg.model_copy(update={"faults": (fault,)}), models, DiagnoserConfig.for_method(method))
        assert row["detections"] == fresh.detections and row["t_f"] == fault.t_s


def test_the_suite_prints_fig9_beside_the_paper_and_writes_one_row_per_run(tmp_path):
    out = tmp_path / "mc.json"
    code = main(["evaluate", "--suite", "monte-carlo", "--runs", "1", "--stride", str(STRIDE), "--setup", "paper", "--methods", "ours", "--workers", "1", "--json", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["suite"] == "monte-carlo" and len(doc["rows"]) == 4
    assert {(r["fault"], r["size"]) for r in doc["rows"]} == {("hard_over", HARD_OVER_SIZES_DEG[0]), ("hard_over", HARD_OVER_SIZES_DEG[148]), ("slow_varying", GAINS[0]), ("slow_varying", GAINS[148])}
    s = doc["summary"]["paper"]["ours"]
    assert s["hard_over"]["false_class"] == "slow_varying" and s["slow_varying"]["false_class"] == "normal"
    for kind in ("hard_over", "slow_varying"):
        rows = [r for r in doc["rows"] if r["fault"] == kind]
        assert s[kind]["fpr_pct"] == 100.0 * sum(r["diagnosis"] == s[kind]["false_class"] for r in rows) / len(rows)


def test_the_printed_table_has_the_papers_numbers_beside_ours():
    out = io.StringIO()
    run_monte_carlo(runs=1, workers=1, methods=("ours",), setups=("paper",), out=out, stride=STRIDE, progress=False)
    text = out.getvalue()
    assert "Fig. 9a" in text and "Fig. 9b" in text
    assert "37.4 @1.275" in text and "62 @0.97" in text and "46.4 @1.04" in text  # Tables 5-6's misdiagnosis shares
    assert "suite: 4 closed-loop runs" in text


def test_results_arrive_in_job_order_with_a_callback_per_job_on_the_pool():
    seen = []
    got = run_jobs(_square_after_a_pause, [5, 1, 4, 0, 3], 2, on_result=seen.append)
    assert got == [25, 1, 16, 0, 9]
    assert sorted(seen) == sorted(got)


def _square_after_a_pause(x: int) -> int:
    # larger jobs finish later, so completion order differs from job order
    import time

    time.sleep(0.02 * x)
    return x * x


def test_cli_refuses_the_scheduler_for_harm_and_what_monte_carlo_cannot_take(capsys):
    for argv, word in (
        (["evaluate", "--suite", "harm", "--scheduler", f"tcp://{LOCALHOST}:8786"], "--scheduler"),
        (["evaluate", "--suite", "monte-carlo", "--profile", "px4"], "--profile"),
        (["evaluate", "--suite", "monte-carlo", "--runs", "101"], "--runs"),
        (["evaluate", "--suite", "holdout", "--stride", "3"], "--stride"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and word in err


def test_an_unreachable_scheduler_is_one_line(monkeypatch, capsys):
    from aftc_companion.research import dask_executor

    monkeypatch.setattr(dask_executor, "CONNECT_TIMEOUT_S", 0.5)
    code = main(["evaluate", "--suite", "monte-carlo", "--runs", "1", "--stride", "295", "--setup", "paper", "--methods", "ours", "--scheduler", f"tcp://{LOCALHOST}:9"])
    assert code == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert err == [err[0]] and "cannot reach the Dask scheduler" in err[0]


def test_the_plugin_refuses_a_worker_of_another_version_and_ships_every_model_file():
    from aftc_companion.research.dask_executor import ModelFilesPlugin

    files = model_files()
    assert {"paper_classifier.manifest.json", "witness_classifier.manifest.json", "paper_hard_over.manifest.json", "paper_slow_varying.manifest.json"} <= set(files)
    with pytest.raises(CampaignError, match="same version"):
        ModelFilesPlugin(files, version="0.0.0-other").setup()


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes, one thread each (a worker is a process, as on a real cluster;
    the forest runtimes' scratch buffers are never shared between threads), on 127.0.0.1."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host=LOCALHOST, dashboard_address=None) as c:
        yield c


def test_a_small_campaign_on_a_two_worker_local_cluster_equals_the_local_pool_and_in_process(cluster):
    jobs = campaign_jobs(("paper", "ours"), ("paper", "random"), runs=1, stride=295)  # one size a class
    pool = run_jobs(run_group, jobs, 2)
    assert pool == run_jobs(run_group, jobs, 1)  # the pool as in process
    assert len(cluster.workers) == 2
    seen = []
    dask = run_jobs(run_group, jobs, 2, scheduler=cluster.scheduler_address, on_result=seen.append)
    assert dask == pool
    assert len(seen) == len(jobs) == 8 and sum(len(r) for r in dask) == 8


def test_the_holdout_suite_on_the_cluster_equals_the_local_pool(cluster):
    from aftc_companion.research.holdout import run_holdout_suite

    local = run_holdout_suite(runs=1, workers=2, out=io.StringIO())
    out = io.StringIO()
    remote = run_holdout_suite(runs=1, out=out, scheduler=cluster.scheduler_address)
    assert remote["rows"] == local["rows"]
    assert f"on the Dask cluster at {cluster.scheduler_address}" in out.getvalue()


def test_an_early_alarm_counts_for_its_class_and_against_the_accuracy():
    from aftc_companion.research.montecarlo import _summary

    def row(diagnosis, early, flight):
        return {"setup": "paper", "method": "ours", "fault": "hard_over", "size": 2.5, "flight": flight, "diagnosis": diagnosis, "early": early}

    rows = [row("hard_over", True, "a"), row("slow_varying", True, "a"), row("hard_over", False, "b"), row("slow_varying", False, "b")]
    s = _summary(rows, ("ours",), ("paper",))["paper"]["ours"]["hard_over"]
    assert s["fpr_pct"] == 50.0  # both slow-varying diagnoses, the early one included
    assert s["accuracy_pct"] == 25.0  # an early hard-over confirmation is not a correct diagnosis
    assert s["wrong"] == {"early hard_over": 1, "early slow_varying": 1, "slow_varying": 1}
    assert (s["flights"], s["flights_alarmed_early"]) == (2, 1)


# --- training data and the hyperparameter search on the same executors -------------------


def _small_witness_set(**kw):
    from aftc_companion.research.training import witness_dataset

    return witness_dataset(runs_per_class=2, normal_runs=3, duration_s=2.0, normal_per_run=5, seed=3, **kw)


def test_training_data_are_the_same_in_process_on_a_pool_and_on_the_cluster(cluster):
    import functools

    here = _small_witness_set()
    assert len(here) > 0 and set(here.y.tolist()) == {0, 1, 2, 3, 4}
    calls = []

    def counting(fn, jobs, **kw):
        calls.append(len(jobs))
        return run_jobs(fn, jobs, **kw)

    for kw in ({"workers": 2}, {"workers": 1, "scheduler": cluster.scheduler_address}):
        calls.clear()
        other = _small_witness_set(executor=functools.partial(counting, models=False, **kw))
        assert calls == [1]  # 11 runs of one length: one batch, through run_jobs
        assert np.array_equal(other.X, here.X) and np.array_equal(other.y, here.y), kw


def test_optimize_on_the_cluster_gives_the_curves_of_the_run_in_process(cluster, tmp_path, capsys):
    # paper_classifier's fitness is the OOB error alone (xi2 = 0, Table 2): no timing in it
    argv = ["optimize", "--quick", "--models", "paper_classifier", "--seeds", "1"]
    assert main([*argv, "--out", str(tmp_path / "here")]) == 0
    assert main([*argv, "--out", str(tmp_path / "dask"), "--scheduler", cluster.scheduler_address]) == 0
    capsys.readouterr()
    here, dask = (json.loads((tmp_path / d / "curves.json").read_text()) for d in ("here", "dask"))
    assert dask == here and here["models"]["paper_classifier"]["lssa"][0]["fitness"]


@pytest.mark.parametrize("command", [["train", "--out", "OUT"], ["optimize", "--quick", "--models", "paper_hard_over", "--seeds", "1"]])
def test_train_and_optimize_name_an_unreachable_scheduler_in_one_line(command, monkeypatch, capsys, tmp_path):
    from aftc_companion.research import dask_executor

    monkeypatch.setattr(dask_executor, "CONNECT_TIMEOUT_S", 0.5)
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in command]
    code = main([*argv, "--scheduler", f"tcp://{LOCALHOST}:9"])
    assert code == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert err == [err[0]] and "cannot reach the Dask scheduler" in err[0] and err[0].startswith(f"aftc {command[0]}: error:")
