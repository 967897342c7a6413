"""``aftc demo`` end to end (lockstep, free ports) and the CLI wiring of run, sitl and demo."""

from __future__ import annotations

import re

import pytest

from aftc_companion.apps import cli

from tests.mavlink_peers import free_udp_port

DEMO_DURATION_S = 2.5


def test_demo_fast_detects_the_fault_and_reports(capsys, tmp_path):
    argv = [
        "demo", "--fast", "--quiet", "--duration", str(DEMO_DURATION_S), "--fault", "hard_over:2@1.5", "--workdir", str(tmp_path),
        "--gcs-port", str(free_udp_port()), "--gcs-local-port", "0", "--onboard-port", str(free_udp_port()), "--onboard-local-port", "0",
    ]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert re.search(r"decision hard_over at 1\.5\d\d s, \d+ ms after the onset, size", out), out
    assert "lockstep timeouts 0" in out and "every fault detected and classified" in out
    assert (tmp_path / "trace.npz").exists() and (tmp_path / "summary.json").exists() and (tmp_path / "companion.tlog").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["sitl", "--gcs-port", "0"], "argument --gcs-port"),
        (["demo", "--fault", "bogus:1@1"], "argument --fault"),
        (["demo", "--fault", "hard_over:2@20", "--duration", "10"], "argument --fault"),
        (["run", "--log-format", "xml"], "log_format"),
    ],
)
def test_subcommands_refuse_bad_arguments_in_one_line(argv, needle, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and needle in err and err.count("\n") == 1, err
