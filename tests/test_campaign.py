"""blf-fleet campaign: perturbed starts inside the envelope, reproducible from the seed, the worst
run as a mission file that flies the same run again, the breach rate's interval."""
import json
from pathlib import Path

import numpy as np
import pytest

from blf_companion.mission import load_mission, mission_from_document
from blf_companion.tools.campaign import Envelope, perturbed_document, run_campaign, wilson_interval
from blf_companion.tools.cli import fleet
from blf_companion.tools.report import compute_metrics
from blf_companion.tools.simulate import simulate

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_3quads.yaml"
RINGS = ROOT / "configs" / "rings_10quads.yaml"


@pytest.mark.parametrize("path", [PAPER, RINGS])
def test_drawn_starts_fill_the_envelope_and_stay_inside_it(path):
    mission = load_mission(path)
    envelope = Envelope.of(mission)
    axes = ("x", "y", "z")
    track = np.array([mission.controller.axes[a].omega_track_m for a in axes])
    pair = np.array([mission.controller.axes[a].omega_pair_m for a in axes])
    ids = list(mission.vehicle_ids)
    reference = np.array([mission.vehicle_reference(v).sample(0.0).position_m for v in ids])
    largest_track, largest_pair = 0.0, 0.0
    for seed in range(40):
        document = perturbed_document(mission, envelope, seed)
        run = mission_from_document(document, "test")            # a valid mission
        assert run.companion.join_s == 0 and run.companion.takeoff_altitude_m is None   # in the air
        assert run.simulation.ground_z_m == mission.simulation.ground_z_m
        errors = np.array([v.initial.position_m for v in run.vehicles]) - reference
        assert np.all(np.abs(errors) <= envelope.track_fraction * track + 1e-12)
        largest_track = max(largest_track, float(np.max(np.abs(errors) / track)))
        for i, j in mission.edges:
            d = np.abs(errors[ids.index(i)] - errors[ids.index(j)])
            assert np.all(d <= envelope.pair_fraction * pair + 1e-12)
            largest_pair = max(largest_pair, float(np.max(d / pair)))
        assert run.simulation.sensor_noise.position_std_m == envelope.position_noise_std_m
        assert run.simulation.wind.gust_std_mps == envelope.gust_std_mps and run.simulation.wind.drag_n_s_per_m > 0
    # The draws reach toward the envelope's edges (not a tiny corner of it).
    assert largest_track > 0.9 * envelope.track_fraction and largest_pair > 0.6 * envelope.pair_fraction


def test_wilson_interval():
    low, high = wilson_interval(0, 200)
    assert low == 0.0 and high == pytest.approx(1.959964 ** 2 / (200 + 1.959964 ** 2))
    low, high = wilson_interval(50, 100)
    assert low < 0.5 < high and high - 0.5 == pytest.approx(0.5 - low)


def test_a_campaign_is_reproducible_and_its_worst_run_flies_again(tmp_path):
    mission = load_mission(PAPER)
    a = run_campaign(mission, tmp_path / "a", runs=3, seed=11, jobs=2, duration_s=1.0)
    b = run_campaign(mission, tmp_path / "b", runs=3, seed=11, jobs=1, duration_s=1.0)
    assert [r["min_barrier_margin"] for r in a["run_records"]] == [r["min_barrier_margin"] for r in b["run_records"]]
    assert [r["seed"] for r in a["run_records"]] == [11, 12, 13]
    saved = json.loads((tmp_path / "a" / "campaign.json").read_text())
    assert saved["runs"] == 3 and len(saved["run_records"]) == 3 and 0 <= saved["breach_rate_95ci"][0]
    assert (tmp_path / "a" / "margins.png").stat().st_size > 0 and (tmp_path / "a" / "campaign.md").is_file()
    worst = min(a["run_records"], key=lambda r: r["min_barrier_margin"])
    assert a["worst_run"]["seed"] == worst["seed"]
    again = simulate(load_mission(tmp_path / "a" / "worst_run.yaml"), tmp_path / "again")
    assert compute_metrics(again.run_dir)["min_barrier_margin"] == worst["min_barrier_margin"]


def test_campaign_command_exit_status_and_bad_input(tmp_path, capsys):
    out = tmp_path / "camp"
    status = fleet(["campaign", str(PAPER), "--runs", "2", "--jobs", "2", "--duration", "1", "--out", str(out),
                    "--quiet"])
    summary = json.loads((out / "campaign.json").read_text())
    assert status == (0 if summary["breaches"] == 0 else 1)
    assert fleet(["campaign", str(PAPER), "--runs", "0"]) == 2
    assert fleet(["campaign", str(PAPER), "--runs", "2", "--track-fraction", "1.5"]) == 2
    assert "track_fraction" in capsys.readouterr().err
