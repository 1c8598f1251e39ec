"""Every shipped model loads and runs with the network blocked: weights come from packages, never URLs;
and nothing the models load sends usage data or writes outside the cache."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from vprdb.models import REGISTRY
from vprdb.models.check import check_models, synthetic_image


class NoNetwork(socket.socket):
    def __init__(self, *args, **kwargs) -> None:
        raise OSError("network access attempted while loading a model")


@pytest.fixture
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(socket, "socket", NoNetwork)
    monkeypatch.setattr(socket, "create_connection", NoNetwork)
    with pytest.raises(OSError):
        socket.create_connection(("example.com", 80))


def test_every_shipped_model_loads_and_runs_offline(offline: None) -> None:
    results = check_models(synthetic_image((320, 240)))
    shipped = [name for name, spec in REGISTRY.items() if spec.shipped]
    assert [name for name, *_ in results] == shipped
    failed = [f"{name}: {message}" for name, ok, _, message in results if not ok]
    assert not failed, "\n".join(failed)
    assert all(ms > 0 for _, _, ms, _ in results)


# What turns OpenVINO's telemetry off besides vprdb: a CI job's variables, or the user's own choice.
TELEMETRY_SWITCHES = ("CI", "TF_BUILD", "JENKINS_URL", "OPENVINO_TELEMETRY_OPTOUT")


def test_openvino_sends_no_usage_data_and_writes_nothing_home(tmp_path: Path) -> None:
    """`import openvino` sends a usage event to Google Analytics and writes a client id and a usage count
    under ~/intel unless told not to; a vprdb process tells it."""
    pytest.importorskip("openvino")
    env = {k: v for k, v in os.environ.items() if k not in TELEMETRY_SWITCHES} | {"HOME": str(tmp_path)}
    code = "import threading, vprdb, openvino; print(sorted(t.name for t in threading.enumerate()))"
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "openvino_telemetry_sender" not in run.stdout
    assert not (tmp_path / "intel").exists()
