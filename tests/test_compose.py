"""docker-compose.yml and docker/ checked against the code, without Docker (tests/e2e/test_docker_compose.py runs them)."""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml

from services.flow.settings import FlowSettings
from services.reward.settings import RewardSettings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = {"reward": (RewardSettings, 8000), "flow": (FlowSettings, 8001)}
ENTRYPOINT_VARS = {"FLOWDANCE_BOOTSTRAP", "FLOWDANCE_BOOTSTRAP_STEPS", "FLOWDANCE_BOOTSTRAP_WORK"}


def dockerfile(name: str) -> list[tuple[str, str]]:
    """(instruction, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    text = (ROOT / COMPOSE["services"][name]["build"]["dockerfile"]).read_text()
    text = re.sub(r"\\\n", " ", text)
    rows = [line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    return [(row.split(None, 1)[0].upper(), row.split(None, 1)[1] if " " in row else "") for row in rows]


def flag(command: list[str], name: str) -> str:
    return command[command.index(name) + 1]


def test_compose_has_exactly_the_two_services():
    assert set(COMPOSE["services"]) == set(SERVICES)
    # Only what Debian's docker-compose (v1) reads too: it rejects the newer top-level `name`.
    assert set(COMPOSE) == {"services", "volumes"}


@pytest.mark.parametrize("name", list(SERVICES))
def test_command_runs_the_service_module_on_its_default_port_and_every_interface(name):
    settings_cls, port = SERVICES[name]
    command = COMPOSE["services"][name]["command"]
    assert command[:3] == ["python", "-m", f"services.{name}"]
    assert importlib.util.find_spec(f"services.{name}.__main__") is not None
    assert int(flag(command, "--port")) == port == settings_cls.model_fields["port"].default
    assert flag(command, "--host") == "0.0.0.0"  # inside the container; published on 127.0.0.1 only
    assert COMPOSE["services"][name]["ports"] == [f"127.0.0.1:{port}:{port}"]
    instructions = dockerfile(name)
    assert ("EXPOSE", str(port)) in instructions
    cmd = [args for op, args in instructions if op == "CMD"]
    assert cmd and yaml.safe_load(cmd[-1]) == command


@pytest.mark.parametrize("name", list(SERVICES))
def test_healthcheck_calls_readyz_on_the_service_port_with_an_existing_script(name):
    check = COMPOSE["services"][name]["healthcheck"]["test"]
    assert check[0] == "CMD" and check[1] == "python"
    script = check[2]
    assert script.startswith("/app/") and (ROOT / script.removeprefix("/app/")).is_file()
    url = urlparse(check[3])
    assert url.path == "/readyz" and url.port == SERVICES[name][1]


@pytest.mark.parametrize("name", list(SERVICES))
def test_environment_names_are_settings_of_that_service(name):
    settings_cls, _ = SERVICES[name]
    known = {f"FLOWDANCE_{field.upper()}" for field in settings_cls.model_fields} | (ENTRYPOINT_VARS if name == "reward" else set())
    assert set(COMPOSE["services"][name]["environment"]) <= known


def test_reward_waits_for_a_healthy_flow_service_and_reaches_it_by_name():
    reward = COMPOSE["services"]["reward"]
    assert reward["depends_on"] == {"flow": {"condition": "service_healthy"}}
    url = urlparse(reward["environment"]["FLOWDANCE_FLOW_URL"])
    assert url.hostname == "flow" and url.port == SERVICES["flow"][1]


def test_compose_runs_on_the_cpu_and_the_gpu_override_reserves_an_nvidia_gpu():
    # docker-compose.yml must start where there is no NVIDIA runtime (a reservation fails there).
    assert all("deploy" not in service for service in COMPOSE["services"].values())
    assert COMPOSE["services"]["reward"]["build"]["args"] == {"ONNXRUNTIME": "onnxruntime"}
    gpu = yaml.safe_load((ROOT / "docker-compose.gpu.yml").read_text())
    assert set(gpu["services"]) == {"reward"}
    assert gpu["services"]["reward"]["build"] == {"args": {"ONNXRUNTIME": "onnxruntime-gpu"}}
    devices = gpu["services"]["reward"]["deploy"]["resources"]["reservations"]["devices"]
    assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]


@pytest.mark.parametrize("name", list(SERVICES))
def test_the_base_image_is_the_public_one_unless_a_build_argument_says_otherwise(name):
    instructions = dockerfile(name)
    assert instructions[:2] == [("ARG", "BASE_IMAGE=python:3.11-slim"), ("FROM", "${BASE_IMAGE}")]


def test_models_volume_is_declared_and_mounted_at_the_model_dir():
    reward = COMPOSE["services"]["reward"]
    assert "models" in COMPOSE["volumes"]
    assert f"models:{reward['environment']['FLOWDANCE_MODEL_DIR']}" in reward["volumes"]


@pytest.mark.parametrize("name", list(SERVICES))
def test_images_hold_the_services_and_install_only_their_extra(name):
    copied = [source for op, args in dockerfile(name) if op == "COPY" for source in shlex.split(args)[:-1]]
    assert "clients" not in copied and "bench" not in copied
    assert {"flowdance_client", "dance", "services"} <= set(copied)
    installs = [args for op, args in dockerfile(name) if op == "RUN" and "pip install" in args and "uninstall" not in args]
    assert installs == ["pip install '.[serve]'"]


@pytest.mark.parametrize("name", list(SERVICES))
def test_every_path_the_dockerfile_copies_or_runs_exists(name):
    assert (ROOT / COMPOSE["services"][name]["build"]["context"]).resolve() == ROOT
    for op, args in dockerfile(name):
        if op == "COPY":
            *sources, _ = shlex.split(args)
            for source in sources:
                assert (ROOT / source).exists(), source
        if op == "ENTRYPOINT":
            script = yaml.safe_load(args)[0]
            path = ROOT / script.removeprefix("/app/")
            assert path.is_file() and os.access(path, os.X_OK), script
    # At the context's root, where the classic builder (docker-compose v1) reads it too.
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".git", ".venv", "demo-out", "runs"} <= set(ignored)


def test_entrypoint_exports_a_servable_model_into_an_empty_folder_then_runs_the_command(tmp_path):
    models = tmp_path / "models"
    env = {**os.environ, "FLOWDANCE_MODEL_DIR": str(models), "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    probe = [sys.executable, "-c", "import sys; from dance.reward.runtime import OnnxEncoders; print('served', OnnxEncoders(sys.argv[1]).info.config_name)", str(models)]
    first = subprocess.run([str(ROOT / "docker/entrypoint.sh"), *probe], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert "exporting an UNTRAINED small model" in first.stdout and first.stdout.strip().endswith("served small")
    again = subprocess.run([str(ROOT / "docker/entrypoint.sh"), "true"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and "serving the model in" in again.stdout
    bad = subprocess.run([str(ROOT / "docker/entrypoint.sh"), "true"], env={**env, "FLOWDANCE_MODEL_DIR": str(tmp_path / "other"), "FLOWDANCE_BOOTSTRAP": "magic"}, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "must be untrained, train or none" in bad.stderr
