"""The shipped service unit (deploy/blf-companion@.service) against the companion's exit
statuses, and one mission file for the whole fleet (the vehicle from the command line or
$BLF_VEHICLE_ID)."""
import configparser
from pathlib import Path

import pytest

from blf_companion import companion_cli as CLI
from blf_companion import flight as F
from test_companion import write_mission

UNIT = Path(__file__).resolve().parents[1] / "deploy" / "blf-companion@.service"


def unit():
    parser = configparser.ConfigParser(interpolation=None, strict=False)
    parser.optionxform = str
    parser.read_string(UNIT.read_text().replace("\\\n", " "))
    return parser


def test_the_unit_restarts_only_a_companion_that_never_commanded_its_vehicle():
    service = unit()["Service"]
    assert service["Restart"] == "no"
    assert service["RestartForceExitStatus"].split() == [str(F.EXIT_NOT_STARTED)]
    prevented = service["RestartPreventExitStatus"].split()
    for code in (F.EXIT_OK, F.EXIT_FAILED, F.EXIT_BAD_INPUT):     # never after a fail-safe or bad input
        assert str(code) in prevented
    assert "SIGKILL" in prevented                                   # killed in flight, maybe
    assert service["KillSignal"] == "SIGTERM"                       # the companion's clean stop (Hold)


def test_the_unit_flies_the_instance_vehicle_from_the_fleets_one_mission_file():
    service = unit()["Service"]
    command = service["ExecStart"].split()
    assert command[command.index("--vehicle") + 1] == "%i"
    assert command[command.index("--config") + 1] == "/etc/blf/mission.yaml"
    assert "Environment=BLF_VEHICLE_ID=%i" in UNIT.read_text().splitlines()


def test_the_vehicle_id_comes_from_the_command_line_else_the_environment():
    assert CLI.vehicle_ids_from([2, 3], {CLI.VEHICLE_ENV: "1"}) == [2, 3]
    assert CLI.vehicle_ids_from(None, {CLI.VEHICLE_ENV: " 4 "}) == [4]
    with pytest.raises(ValueError, match="set \\$BLF_VEHICLE_ID"):
        CLI.vehicle_ids_from(None, {})
    with pytest.raises(ValueError, match="not a vehicle id"):
        CLI.vehicle_ids_from(None, {CLI.VEHICLE_ENV: "two"})


def test_the_environment_chooses_the_vehicle_of_the_mission(tmp_path, capsys, monkeypatch):
    config = write_mission(tmp_path)
    monkeypatch.setenv(CLI.VEHICLE_ENV, "9")
    assert CLI.main(["--config", str(config)]) == F.EXIT_BAD_INPUT
    assert "no vehicle 9" in capsys.readouterr().err
    monkeypatch.delenv(CLI.VEHICLE_ENV)
    assert CLI.main(["--config", str(config)]) == F.EXIT_BAD_INPUT
    assert "BLF_VEHICLE_ID" in capsys.readouterr().err
