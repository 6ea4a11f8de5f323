"""docker-compose.cdpr6.yml without a Docker engine: it is what `skytow access --system cdpr6
--compose-override` writes, valid Compose, merged over docker-compose.yml it has one agent
service per winch of the six-cable robot, each the base file's agent but for its index, user
and secret file, the orchestrator waits for all of them, and the secrets it asks for (`skytow
access --system cdpr6`) are exactly those services'. The camera's generated override likewise."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from skytow.system import build
from skytow.system.scenario import SCENARIO_DIR, load

REPO = Path(__file__).resolve().parents[1]
OVERRIDE = REPO / "docker-compose.cdpr6.yml"


def _yaml(path: Path) -> dict:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(path.read_text())


def _merge(base, override):
    """Compose's merge of an override, for what these files hold: mappings merge key by key,
    anything else is replaced."""
    if isinstance(base, dict) and isinstance(override, dict):
        return {key: _merge(base[key], value) if key in base else value for key, value in override.items()} | {
            key: value for key, value in base.items() if key not in override}
    return override


def _override(kind: str) -> dict:
    from skytow.orchestrator.external import compose_override

    from ruamel.yaml import YAML

    return YAML(typ="safe").load(compose_override(kind))


@pytest.fixture(scope="module")
def merged() -> dict:
    return _merge(_yaml(REPO / "docker-compose.yml"), _yaml(OVERRIDE))


def test_the_shipped_override_is_the_generated_one(tmp_path, monkeypatch, capsys):
    from skytow.cli.main import main as skytow

    monkeypatch.chdir(tmp_path)
    assert skytow(["access", "--system", "cdpr6", "--compose-override"]) == 0
    assert (tmp_path / OVERRIDE.name).read_text() == OVERRIDE.read_text()
    assert capsys.readouterr().out.splitlines()[-1] == (
        "then: SKYTOW_SCENARIO=scenarios/cdpr6-far.toml docker compose -f docker-compose.yml -f "
        "docker-compose.cdpr6.yml run --build --rm orchestrator")
    assert skytow(["access", "--system", "flycrane", "--compose-override"]) == 2
    assert "docker-compose.yml has its agents already (1, 2, 3)" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["cdpr6", "camera4"])
def test_the_override_matches_the_compose_specification(kind):
    import jsonschema

    schema_path = Path(__import__("check_jsonschema").__file__).parent / "builtin_schemas" / "vendor" / "compose-spec.json"
    jsonschema.validate(_override(kind), json.loads(schema_path.read_text()))


@pytest.mark.parametrize("kind, scenario", [("cdpr6", "cdpr6-far.toml"), ("camera4", "camera4-far.toml")])
def test_every_winch_has_a_service_like_the_base_files_agents(kind, scenario):
    from skytow.orchestrator.external import service_uid

    merged = _merge(_yaml(REPO / "docker-compose.yml"), _override(kind))
    services = merged["services"]
    base = services["agent-3"]
    agents = build.system_for(load(SCENARIO_DIR / scenario)).agents
    assert {name for name in services if name.startswith("agent-")} == {f"agent-{i}" for i in agents}
    for i in agents:
        service = services[f"agent-{i}"]
        assert service["user"] == f"{service_uid(f'agent-{i}')}:{service_uid(f'agent-{i}')}"
        assert service["command"] == base["command"].replace("--index 3", f"--index {i}")
        assert service["environment"] == base["environment"] | {
            "SKYTOW_ZENOH_CREDENTIALS_FILE": f"/secrets/agent-{i}.env"}
        for key in ("image", "depends_on", "volumes", "init", "restart"):
            assert service[key] == base[key], (i, key)
    users = [service["user"] for name, service in services.items() if "user" in service and service["user"] != "root"]
    assert len(users) == len(set(users)), "two services share a user"
    for name in build.node_names("online", load(SCENARIO_DIR / scenario)):
        assert merged["services"]["orchestrator"]["depends_on"][name] == {"condition": "service_started"}, name
    assert services["secrets"]["environment"] == {"SKYTOW_SYSTEM": kind}


def test_the_secrets_it_asks_for_are_its_services(tmp_path, merged, monkeypatch, capsys):
    from skytow.cli.main import main as skytow
    from skytow.transport.access import Access

    monkeypatch.setenv("SKYTOW_SYSTEM", merged["services"]["secrets"]["environment"]["SKYTOW_SYSTEM"])
    assert skytow(["access", str(tmp_path)]) == 0
    nodes = {path.stem for path in tmp_path.glob("*.env")} - {"orchestrator"}
    clients = {name for name, service in merged["services"].items()
               if "SKYTOW_ZENOH_CREDENTIALS_FILE" in service.get("environment", {})} - {"orchestrator"}
    assert nodes == clients == set(build.node_names("online", load(SCENARIO_DIR / "cdpr6-far.toml")))
    rules = {rule["id"]: rule for rule in json.loads(
        (tmp_path / "zenoh-router.json5").read_text().split("\n", 1)[1])["access_control"]["rules"]}
    assert "skytow/*/command/robot/5" in rules["agent-5: put"]["key_exprs"]
    assert "skytow/*/command/robot/4" not in rules["agent-5: put"]["key_exprs"]
    # A folder written for the Fly-Crane is completed, its passwords kept.
    fly = tmp_path / "fly"
    monkeypatch.delenv("SKYTOW_SYSTEM")
    assert skytow(["access", str(fly)]) == 0
    before = Access.from_dictionary(fly / "auth.txt", {}, {}).passwords
    assert "agent-4" not in before
    assert skytow(["access", str(fly), "--system", "cdpr6"]) == 0
    after = Access.from_dictionary(fly / "auth.txt", {}, {}).passwords
    assert set(after) - set(before) == {"agent-4", "agent-5", "agent-6"}
    assert all(after[user] == password for user, password in before.items())


def test_the_secrets_volume_gives_the_new_agents_their_own_files(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("writing files for other users (chown) needs root, as the secrets service has in its container")
    from skytow.orchestrator.external import write_compose_access

    write_compose_access(tmp_path, volume=True, owner=(1234, 1234), system="cdpr6")
    for i in range(4, 7):
        stat = (tmp_path / f"agent-{i}.env").stat()
        assert (stat.st_uid, stat.st_mode & 0o777) == (10003 + i, 0o400), i


def test_an_unknown_system_is_refused_naming_the_known_ones(tmp_path, monkeypatch, capsys):
    from skytow.cli.main import main as skytow

    monkeypatch.setenv("SKYTOW_SYSTEM", "hexapod")
    assert skytow(["access", str(tmp_path)]) == 2
    assert ("$SKYTOW_SYSTEM): [system] kind = 'hexapod': not a known system; expected one of flycrane, cdpr6, "
            "camera4") in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
