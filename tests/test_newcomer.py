"""A newcomer's first steps: the README's square mission validates and simulates; validate
prints every problem of a broken mission, one line each, inherited keys pointed at
vehicle_defaults; a ground start without a ground is explained or implied; the shipped JSON
Schema is the loader's schema and accepts the shipped missions; every tool has --version;
printed figures are rounded."""
import copy
import json
import re
from pathlib import Path

import pytest
import yaml

from blf_companion import companion_cli
from blf_companion.mission import json_schema, load_mission
from blf_companion.tools import cli
from blf_companion.version import package_version
from sim_plant import cli as plant_cli

ROOT = Path(__file__).resolve().parent.parent


def readme_square_mission() -> str:
    text = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- square-mission[^>]*-->\s*```yaml\n(.*?)```", text, re.S)
    assert block, "README: the square mission block is missing"
    return block.group(1)


def significant_digits(number: str) -> int:
    return len(number.split("e")[0].replace(".", "").lstrip("0"))


def write(tmp_path, document, name="mission.yaml") -> Path:
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else yaml.safe_dump(document))
    return path


def square() -> dict:
    return yaml.safe_load(readme_square_mission())


def test_readme_square_mission_validates_and_simulates(tmp_path, capsys):
    path = write(tmp_path, readme_square_mission())
    assert cli.fleet(["validate", str(path)]) == 0
    assert f"{path}: ok (4 vehicles, 4 edges" in capsys.readouterr().out
    status = cli.fleet(["simulate", str(path), "--out", str(tmp_path / "run"), "--no-compare", "--quiet",
                        "--duration", "8"])
    out = capsys.readouterr().out
    assert status == 0
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["status"] == "completed"
    final = next(line for line in out.splitlines() if line.startswith("variant"))
    assert "completed" in final
    figures = re.findall(r"\d+\.\d+(?:e-?\d+)?", final)
    assert figures and all(significant_digits(f) <= 4 for f in figures), final     # rounded


def test_validate_prints_every_problem_one_line_each(tmp_path, capsys):
    document = square()
    document["controller"]["gains"]["z"]["k_pos"] = -1.0
    document["controller"]["colour"] = "red"
    document["vehicle_defaults"]["mass_kg"] = -2.0                # inherited by all four vehicles
    del document["vehicle_defaults"]["max_thrust_n"]              # now missing in all four
    path = write(tmp_path, document)
    assert cli.fleet(["validate", str(path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith(f"blf-fleet: {path}: ") for line in lines), lines
    paths = [line.split(": ")[2] for line in lines]
    assert sorted(paths) == sorted(["controller.colour", "controller.gains.z.k_pos", "vehicle_defaults.mass_kg"]
                                   + [f"vehicles[{i}].max_thrust_n" for i in range(4)])
    missing = [line for line in lines if "max_thrust_n" in line]
    assert all("give it here or in vehicle_defaults" in line for line in missing)


def test_a_vehicle_inheriting_a_value_that_fails_there_is_pointed_at_vehicle_defaults(tmp_path, capsys):
    document = square()
    document["vehicle_defaults"]["max_torque_nm"] = [3.0, 3.0]   # two items where three belong
    path = write(tmp_path, document)
    assert cli.fleet(["validate", str(path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert [line.split(": ")[2] for line in lines] == ["vehicle_defaults.max_torque_nm"]


def test_ground_start_without_a_ground(tmp_path, capsys):
    document = square()
    del document["simulation"]
    path = write(tmp_path, document)
    assert cli.fleet(["validate", str(path)]) == 0                # one height: the ground is implied
    out = capsys.readouterr().out
    assert "simulation.ground_z_m: not given" in out and "z = 0 m" in out
    assert load_mission(path).simulation.ground_z_m == 0.0
    document["vehicles"][2]["initial"]["position_m"][2] = 0.5
    path = write(tmp_path, document)
    assert cli.fleet(["validate", str(path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"{path}: simulation.ground_z_m: required with companion.takeoff_altitude_m" in lines[0]
    document["simulation"] = {"ground_z_m": 0.0}                  # a vehicle above the ground given
    path = write(tmp_path, document)
    assert cli.fleet(["validate", str(path)]) == 2
    assert "vehicles[2].initial.position_m: z = 0.5 m is not on the ground" in capsys.readouterr().err


def test_shipped_json_schema_is_the_loaders_schema():
    shipped = json.loads((ROOT / "configs" / "mission.schema.json").read_text())
    assert shipped == json.loads(json.dumps(json_schema())), "run: blf-fleet schema --out configs/mission.schema.json"


def conforms(value, schema) -> bool:
    """The JSON Schema keywords json_schema() uses, checked (a small validator for the test)."""
    if "anyOf" in schema:
        return any(conforms(value, s) for s in schema["anyOf"])
    if "oneOf" in schema:
        return sum(conforms(value, {**s, "type": "object"}) for s in schema["oneOf"]) == 1
    if "const" in schema and value != schema["const"]:
        return False
    if "enum" in schema and value not in schema["enum"]:
        return False
    kinds = schema.get("type")
    kinds = [kinds] if isinstance(kinds, str) else kinds or []
    python = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    if kinds and not any(
            (isinstance(value, (int, float)) and not isinstance(value, bool) if k == "number" else
             isinstance(value, int) and not isinstance(value, bool) if k == "integer" else
             isinstance(value, python[k])) for k in kinds):
        return False
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if ("minimum" in schema and value < schema["minimum"]) or (
                "exclusiveMinimum" in schema and value <= schema["exclusiveMinimum"]) or (
                "maximum" in schema and value > schema["maximum"]) or (
                "exclusiveMaximum" in schema and value >= schema["exclusiveMaximum"]):
            return False
    if isinstance(value, str) and "pattern" in schema and not re.search(schema["pattern"], value):
        return False
    if isinstance(value, list):
        if len(value) < schema.get("minItems", 0) or len(value) > schema.get("maxItems", len(value)):
            return False
        return all(conforms(v, schema.get("items", {})) for v in value)
    if isinstance(value, dict):
        properties = schema.get("properties", {})
        if any(k not in value for k in schema.get("required", [])):
            return False
        if schema.get("additionalProperties") is False and any(k not in properties for k in value):
            return False
        return all(conforms(v, properties[k]) for k, v in value.items() if k in properties)
    return True


def test_json_schema_accepts_the_shipped_missions_and_rejects_broken_ones():
    schema = json_schema()
    missions = [yaml.safe_load(p.read_text()) for p in sorted((ROOT / "configs").glob("*.yaml"))]
    missions.append(square())
    assert len(missions) >= 5
    for mission in missions:
        assert conforms(mission, schema)
    broken = copy.deepcopy(square())
    broken["vehicle_defaults"]["mass_kg"] = -1.0
    assert not conforms(broken, schema)
    broken = copy.deepcopy(square())
    broken["reference"]["type"] = "spiral"
    assert not conforms(broken, schema)
    broken = copy.deepcopy(square())
    broken["companion"]["colour"] = "red"
    assert not conforms(broken, schema)


@pytest.mark.parametrize("parser", [cli._fleet_parser, companion_cli.build_parser, plant_cli.build_parser])
def test_every_tool_has_version(parser, capsys):
    with pytest.raises(SystemExit) as info:
        parser().parse_args(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"{parser().prog} {package_version()}"


def test_figures_are_rounded():
    assert cli.figure(0.002701977350965938) == "0.002702"
    assert cli.figure(None) == cli.figure(float("nan")) == "n/a"
    assert cli.figure(12) == "12"
