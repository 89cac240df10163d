"""deploy/ray/serve.yaml and deploy/kuberay/rayservice.yaml checked against the code and against Ray
Serve's own config schema (no Kubernetes here: the RayService's fields that matter are checked by hand)."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import ray
import yaml
from ray.serve.schema import ServeApplicationSchema, ServeDeploySchema

from services.cluster.app import APP_NAME, ClusterArgs
from services.flow.settings import FlowSettings
from services.reward.settings import RewardSettings

ROOT = Path(__file__).resolve().parents[1]
SERVE_CONFIG = yaml.safe_load((ROOT / "deploy" / "ray" / "serve.yaml").read_text())
RAY_SERVICE = yaml.safe_load((ROOT / "deploy" / "kuberay" / "rayservice.yaml").read_text())
SERVE_PORT = 8000


def _check_serve_config(config: dict) -> dict:
    """The config as Ray Serve validates it (`serve run` / `serve deploy`); its one application's args as ClusterArgs."""
    ServeDeploySchema.model_validate(config)
    # The schema ignores unknown keys, which Serve would then ignore too: a typo must fail here.
    assert set(config) <= set(ServeDeploySchema.model_fields)
    (app,) = config["applications"]
    assert set(app) <= set(ServeApplicationSchema.model_fields)
    assert (app["name"], app["route_prefix"]) == (APP_NAME, "/")
    module, _, name = app["import_path"].partition(":")
    assert callable(getattr(importlib.import_module(module), name))
    args = ClusterArgs(**app["args"])
    # Every key means something: a typo would otherwise fall back to a default silently.
    assert set(app["args"]) <= set(ClusterArgs.model_fields)
    RewardSettings(**args.reward)
    FlowSettings(**args.flow)
    assert set(args.reward) <= set(RewardSettings.model_fields) and set(args.flow) <= set(FlowSettings.model_fields)
    assert Path(args.reward["model_dir"]).is_absolute(), "replicas run in Ray's session folder: a relative model_dir means nothing there"
    assert 1 <= args.min_replicas <= args.max_replicas
    assert config["http_options"]["port"] == SERVE_PORT and config["http_options"]["host"] == "0.0.0.0"
    return app


def test_serve_config_is_valid_for_ray_serve_and_the_application():
    _check_serve_config(SERVE_CONFIG)


def test_rayservice_runs_the_same_application():
    assert (RAY_SERVICE["apiVersion"], RAY_SERVICE["kind"]) == ("ray.io/v1", "RayService")
    embedded = yaml.safe_load(RAY_SERVICE["spec"]["serveConfigV2"])
    _check_serve_config(embedded)
    assert embedded == SERVE_CONFIG


def _containers(group: dict) -> list[dict]:
    return group["template"]["spec"]["containers"]


def test_rayservice_cluster_matches_the_ray_extra_and_has_gpus_for_the_replicas():
    cluster = RAY_SERVICE["spec"]["rayClusterConfig"]
    # The image's Ray must be the one the application was built for.
    pinned = re.search(r'"ray\[serve\]>=([0-9.]+),', (ROOT / "pyproject.toml").read_text()).group(1)
    assert cluster["rayVersion"].startswith(pinned)
    assert ray.__version__.startswith(pinned)
    (head,) = _containers(cluster["headGroupSpec"])
    assert head["name"] == "ray-head"
    assert {p["containerPort"] for p in head["ports"]} >= {6379, 8265, 10001, SERVE_PORT}
    (gpu_group,) = cluster["workerGroupSpecs"]
    (worker,) = _containers(gpu_group)
    assert worker["image"] == head["image"]
    requests, limits = worker["resources"]["requests"], worker["resources"]["limits"]
    assert int(requests["nvidia.com/gpu"]) == int(limits["nvidia.com/gpu"]) >= 1
    # With gpus_per_replica auto each reward replica takes a GPU: the workers can hold max_replicas.
    args = ClusterArgs(**SERVE_CONFIG["applications"][0]["args"])
    assert args.gpus_per_replica == "auto"
    assert gpu_group["maxReplicas"] * int(limits["nvidia.com/gpu"]) >= args.max_replicas
    assert gpu_group["minReplicas"] <= gpu_group["replicas"] <= gpu_group["maxReplicas"]
    assert cluster["enableInTreeAutoscaling"] is True
    # The head takes no replicas: every reward replica lands on a GPU worker.
    assert cluster["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"


def test_rayservice_workers_are_ready_on_readyz_and_mount_the_model():
    cluster = RAY_SERVICE["spec"]["rayClusterConfig"]
    model_dir = ClusterArgs(**SERVE_CONFIG["applications"][0]["args"]).reward["model_dir"]
    for group in [cluster["headGroupSpec"], *cluster["workerGroupSpecs"]]:
        (container,) = _containers(group)
        volumes = {v["name"]: v for v in group["template"]["spec"]["volumes"]}
        mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
        assert model_dir in mounts and "persistentVolumeClaim" in volumes[mounts[model_dir]]
    (worker,) = _containers(cluster["workerGroupSpecs"][0])
    probe = worker["readinessProbe"]["httpGet"]
    assert (probe["path"], probe["port"]) == ("/readyz", SERVE_PORT)
    assert SERVE_PORT in {p["containerPort"] for p in worker["ports"]}


def test_the_ray_image_installs_the_ray_extra_on_the_pinned_ray():
    text = (ROOT / "docker" / "ray.Dockerfile").read_text()
    pinned = re.search(r'"ray\[serve\]>=([0-9.]+),', (ROOT / "pyproject.toml").read_text()).group(1)
    assert re.search(rf"^ARG RAY_IMAGE=rayproject/ray:{re.escape(pinned)}[.0-9]*-py311", text, flags=re.M)
    assert "pip install '.[ray]'" in text
    for copied in re.findall(r"^COPY --chown=ray (\S+)", text, flags=re.M):
        assert (ROOT / copied).exists(), copied


def test_every_node_runs_serve_with_the_haproxy_ingress_the_tests_and_bench_use():
    from ray.serve._private import constants

    from services.cluster.local import INGRESS_ENV

    ((name, value),) = INGRESS_ENV["haproxy"].items()
    # The variable Serve reads for it, on this Ray: a rename in a later Ray fails here, not in a cluster.
    assert hasattr(constants, name)
    cluster = RAY_SERVICE["spec"]["rayClusterConfig"]
    for group in [cluster["headGroupSpec"], *cluster["workerGroupSpecs"]]:
        (container,) = _containers(group)
        assert {"name": name, "value": value} in container.get("env", []), container["name"]
    assert f"export {name}={value}" in (ROOT / "deploy" / "ray" / "serve.yaml").read_text()
