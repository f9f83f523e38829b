"""Deployment files: Kubernetes manifests against the Kubernetes schemas, and what the image and compose promise."""

from __future__ import annotations

import re
import shutil
import subprocess
from typing import Any

import kubernetes_validate
import pytest
import yaml

from tests.conftest import REPO

DOCKER = REPO / "docker"


def manifests() -> list[dict[str, Any]]:
    docs = []
    for f in sorted((DOCKER / "kubernetes").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(f.read_text()) if d]
    return docs


@pytest.mark.parametrize("doc", manifests(), ids=lambda d: f"{d['kind']}/{d['metadata']['name']}")
def test_manifest_is_valid_kubernetes(doc: dict[str, Any]) -> None:
    kubernetes_validate.validate(doc, kubernetes_validate.latest_version(), strict=True)


def _by_kind(kind: str) -> dict[str, Any]:
    return next(d for d in manifests() if d["kind"] == kind)


def test_deployment_probes_drain_and_volumes() -> None:
    dep = _by_kind("Deployment")["spec"]["template"]["spec"]
    c = dep["containers"][0]
    assert c["startupProbe"]["httpGet"]["path"] == "/readyz"
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    env = {e["name"]: e["value"] for e in c["env"]}
    drain = float(env["SIMPLACE_DRAIN_TIMEOUT_S"])
    pre_stop = float(re.search(r"sleep\((\d+)\)", " ".join(c["lifecycle"]["preStop"]["exec"]["command"])).group(1))
    assert dep["terminationGracePeriodSeconds"] > drain + pre_stop
    mounts = {m["name"]: m for m in c["volumeMounts"]}
    assert mounts["index"]["readOnly"] is True and mounts["index"]["mountPath"] == "/index"
    assert c["resources"]["requests"]["cpu"] and c["resources"]["limits"]["memory"]
    assert dep["securityContext"]["runAsNonRoot"] is True
    hpa = _by_kind("HorizontalPodAutoscaler")["spec"]
    assert hpa["scaleTargetRef"]["name"] == _by_kind("Deployment")["metadata"]["name"]
    svc = _by_kind("Service")["spec"]
    assert svc["selector"] == _by_kind("Deployment")["spec"]["selector"]["matchLabels"]


def test_dockerfile_promises() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    assert len(re.findall(r"^FROM ", text, re.M)) == 2  # multi-stage
    final = text.split("\nFROM ")[-1]
    assert re.search(r"^USER simplace$", final, re.M)
    assert "HEALTHCHECK" in final and "/healthz" in final
    assert re.search(r"^EXPOSE 8000$", final, re.M) and re.search(r"^STOPSIGNAL SIGTERM$", final, re.M)
    assert "torch==2.13.0" in text and "gcc" not in final and "pip install" not in final
    assert 'VOLUME ["/index"]' in final


def test_compose_builds_then_serves() -> None:
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    api, index = doc["services"]["api"], doc["services"]["index"]
    assert api["depends_on"]["index"]["condition"] == "service_completed_successfully"
    assert index["command"][:2] == ["index", "build"] and "--if-missing" in index["command"]
    assert api["restart"] == "unless-stopped" and "readyz" in " ".join(api["healthcheck"]["test"])
    assert any(v.endswith(":/index:ro") for v in api["volumes"])


def test_the_container_and_the_readmes_default_index_are_built_alike() -> None:
    """One default: the compose file's index and scripts/serve-default.sh's take the network and the descriptor
    from `index build`'s defaults (app/defaults.py), so they cannot drift apart again."""
    from app.cli import build_parser
    from app.defaults import DEFAULT_DESCRIPTOR, DEFAULT_SEGMENTER

    command = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]["index"]["command"]
    script = (DOCKER.parent / "scripts" / "serve-default.sh").read_text()
    build = re.search(r"simplace index build[^\n]*", script)
    assert build is not None
    for flag in ("--descriptor", "--segmenter"):
        assert flag not in command and flag not in build.group(0)
    args = build_parser().parse_args(["index", "build", "--images", "x", "--out", "y"])
    assert (args.segmenter, args.descriptor) == (DEFAULT_SEGMENTER, DEFAULT_DESCRIPTOR) == (
        "espnetv2-s2.0-cityscapes", "encoder-grid")  # fmt: skip


def _named(kind: str, name: str) -> dict[str, Any]:
    return next(d for d in manifests() if d["kind"] == kind and d["metadata"]["name"] == name)


def test_the_manifests_share_records_and_keep_replicas_through_disruptions() -> None:
    api = _named("Deployment", "simplace")["spec"]["template"]["spec"]["containers"][0]
    env = {e["name"]: e["value"] for e in api["env"]}
    redis_svc = _named("Service", "simplace-redis")
    assert (
        env["SIMPLACE_RECORDS"] == f"redis://{redis_svc['metadata']['name']}:{redis_svc['spec']['ports'][0]['port']}/0"
    )
    assert float(env["SIMPLACE_INDEX_WATCH_S"]) > 0  # every replica follows a new version by itself
    redis = _named("Deployment", "simplace-redis")["spec"]["template"]["spec"]["containers"][0]
    assert "--maxmemory" in redis["args"] and "volatile-ttl" in redis["args"]
    pdb = _named("PodDisruptionBudget", "simplace")["spec"]
    assert pdb["maxUnavailable"] == 1
    assert pdb["selector"]["matchLabels"] == _named("Deployment", "simplace")["spec"]["selector"]["matchLabels"]


def test_compose_runs_replicas_behind_a_health_checked_balancer() -> None:
    doc = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    api, lb, redis = doc["services"]["api"], doc["services"]["lb"], doc["services"]["redis"]
    assert api["deploy"]["replicas"] == "${SIMPLACE_REPLICAS:-3}" and "ports" not in api  # reached through lb only
    assert api["environment"]["SIMPLACE_RECORDS"] == "redis://redis:6379/0"
    assert "--maxmemory" in redis["command"]
    assert any(v.startswith("./haproxy.cfg:") for v in lb["volumes"])
    cfg = (DOCKER / "haproxy.cfg").read_text()
    assert "option httpchk GET /readyz" in cfg and "server-template api" in cfg and "option redispatch" in cfg


@pytest.mark.skipif(shutil.which("haproxy") is None, reason="haproxy is not installed (CI installs it)")
def test_the_balancers_configuration_is_valid_haproxy() -> None:
    done = subprocess.run(["haproxy", "-c", "-f", str(DOCKER / "haproxy.cfg")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_deployments_turn_the_fleets_traffic_into_references() -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    assert compose["api"]["environment"]["SIMPLACE_INGEST_DIR"] == "/spool"
    worker = compose["ingest"]["command"]
    assert worker[:2] == ["index", "ingest"] and "--wait" in worker and "--every" in worker
    assert "index:/index" in compose["ingest"]["volumes"]  # the writer mounts the index read-write
    job = _named("CronJob", "simplace-ingest")["spec"]
    assert job["concurrencyPolicy"] == "Forbid"  # one writer at a time, and the lock besides
    args = job["jobTemplate"]["spec"]["template"]["spec"]["containers"][0]["args"]
    assert args[:2] == ["index", "ingest"] and "--wait" in args
    api = _named("Deployment", "simplace")["spec"]["template"]["spec"]["containers"][0]
    assert {e["name"]: e["value"] for e in api["env"]}["SIMPLACE_INGEST_DIR"] == "/spool"
