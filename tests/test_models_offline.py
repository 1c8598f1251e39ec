"""Every shipped model loads and runs with the network blocked: weights come from packages, never URLs."""

from __future__ import annotations

import socket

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
