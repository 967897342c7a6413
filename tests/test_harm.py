"""The do-no-harm suite's parts (``aftc evaluate --suite harm`` flies them as processes)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from aftc_companion.research.harm import PERTURBATIONS, harm_scenario, no_companion

from tests.mavlink_peers import free_udp_port


def test_scenarios_are_seeded_and_cover_every_perturbation():
    scenarios = [harm_scenario(i) for i in range(210)]
    assert scenarios == [harm_scenario(i) for i in range(210)]
    assert {s["perturbation"] for s in scenarios} == set(PERTURBATIONS)
    assert 0.55 < sum(s["fault"] is not None for s in scenarios) / 210 < 0.85
    assert {s["fault"].split(":")[0] for s in scenarios if s["fault"]} == {"hard_over", "slow_varying", "stuck", "outlier"}


def test_the_baseline_in_process_is_the_vehicle_process_without_a_companion(tmp_path):
    """The suite compares each flight with the same flight without a companion, computed in
    process: it must be what `aftc sitl` flies alone, to the last digit."""
    sc = {"seed": 500_123, "fault": "hard_over:2.5@1.0"}
    out = tmp_path / "v.json"
    subprocess.run([sys.executable, "-m", "sitl_shim.mavlink", "--duration", "2", "--seed", str(sc["seed"]), "--fault", sc["fault"],
                    "--onboard-port", str(free_udp_port()), "--onboard-local-port", "0", "--gcs-port", str(free_udp_port()), "--gcs-local-port", "0",
                    "--summary-json", str(out), "--trace", str(tmp_path / "t.npz"), "--log-level", "warning"], check=True, timeout=60)
    flown = json.loads(out.read_text(encoding="utf-8"))["metrics"]
    assert no_companion(sc, flight_s=2.0)["iae_deg_s"] == pytest.approx(flown["iae_deg_s"], rel=1e-12)
