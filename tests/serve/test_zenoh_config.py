"""The shared zenoh config builder: explicit endpoints, scouting off, a config file under the settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nr3d_serve.errors import ConfigError, TransportError
from nr3d_serve.process import free_port
from nr3d_serve.settings import Settings
from nr3d_serve.zenoh_config import (
    RX_SLACK_BYTES,
    build_zenoh_config,
    config_from_settings,
    open_session,
    set_key,
)


def test_endpoints_mode_and_scouting() -> None:
    c = build_zenoh_config("client", listen=None, connect="tcp/127.0.0.1:7447, tcp/127.0.0.1:7448,")
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    set_key(c, "connect/retry", {"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5})
    assert json.loads(c.get_json("connect/retry"))["period_max_ms"] == 200
    with pytest.raises(ConfigError, match="cannot set no_such/key"):  # zenoh's refusal, as a ConfigError
        set_key(c, "no_such/key", 1)


def test_config_file_is_the_base_and_settings_override_it(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text(
        '{ mode: "client", scouting: { multicast: { enabled: true } }, queries_default_timeout: 1234 }'
    )
    s = Settings(zenoh_config=f, zenoh_mode="peer", zenoh_listen=["tcp/127.0.0.1:0"])
    c = config_from_settings(s)
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("queries_default_timeout")) == 1234
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_a_config_files_endpoints_stay_when_the_settings_name_none(tmp_path: Path) -> None:
    """NR3D_ZENOH_LISTEN / CONNECT replace the file's endpoints only when set (docs/serving.md)."""
    f = tmp_path / "z.json5"
    f.write_text(
        '{ listen: { endpoints: ["tcp/127.0.0.1:7998"] }, connect: { endpoints: ["tcp/127.0.0.1:7999"] } }'
    )
    c = config_from_settings(Settings(zenoh_config=f))
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    c = config_from_settings(Settings(zenoh_config=f, zenoh_connect="tcp/127.0.0.1:7447"))
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7998"]


def test_a_session_that_cannot_open_is_a_transport_error() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first = open_session(build_zenoh_config("peer", listen=endpoint))
    try:
        with pytest.raises(TransportError, match="cannot open a zenoh session"):
            open_session(build_zenoh_config("peer", listen=endpoint))  # the endpoint is in use
    finally:
        first.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mode": "server"}, "zenoh mode 'server'"),
        ({"connect": "127.0.0.1:7447"}, "not of the form <proto>/<address>"),
        ({"listen": "tcp/"}, "not of the form <proto>/<address>"),
        ({"config_file": "/nonexistent/z.json5"}, "does not exist"),
    ],
)
def test_bad_values_are_config_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        build_zenoh_config(**kwargs)


def test_a_broken_config_file_is_named(tmp_path: Path) -> None:
    f = tmp_path / "broken.json5"
    f.write_text("{ mode: ")
    with pytest.raises(ConfigError, match=r"broken\.json5"):
        build_zenoh_config(config_file=f)


def test_the_service_session_drops_messages_over_its_body_limit_before_buffering_them(tmp_path: Path) -> None:
    """Zenoh reassembles a message whole before the service sees it (1 GiB by default): the service's session
    caps it near NR3D_MAX_BODY_BYTES, and a config file's own lower cap stays."""
    c = config_from_settings(Settings(max_body_bytes=1_000_000))
    assert json.loads(c.get_json("transport/link/rx/max_message_size")) == 1_000_000 + RX_SLACK_BYTES
    f = tmp_path / "z.json5"
    f.write_text("{transport: {link: {rx: {max_message_size: 500000}}}}")
    c = config_from_settings(Settings(zenoh_config=f, max_body_bytes=1_000_000))
    assert json.loads(c.get_json("transport/link/rx/max_message_size")) == 500_000
