"""The one place that turns connection settings into a ``zenoh.Config`` (the service and the robot side share it).

Explicit endpoints, multicast scouting off unless asked for (closed robot networks; and it keeps test sessions
on loopback from finding each other), and an optional JSON5 file for what plain settings do not cover: TLS
certificates, user/password authentication, access-control rules by key expression. Values set here override
the same keys of the file.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nr3d_serve.errors import ConfigError

if TYPE_CHECKING:  # zenoh is imported lazily: building a Settings or importing remote.py stays cheap
    import zenoh

MODES = ("peer", "client", "router")
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")


def split_endpoints(value: str | Sequence[str] | None) -> list[str]:
    """``"tcp/a:1, tcp/b:2"`` or a list -> a validated list of endpoints."""
    if value is None:
        return []
    items = (
        [p.strip() for p in value.split(",")] if isinstance(value, str) else [str(p).strip() for p in value]
    )
    items = [p for p in items if p]
    for e in items:
        if not _ENDPOINT_RE.match(e):
            raise ConfigError(
                f"zenoh endpoint {e!r} is not of the form <proto>/<address>, e.g. tcp/127.0.0.1:7447"
            )
    return items


def build_zenoh_config(
    mode: str = "peer",
    listen: str | Sequence[str] | None = None,
    connect: str | Sequence[str] | None = None,
    config_file: str | Path | None = None,
    multicast: bool = False,
) -> zenoh.Config:
    """A zenoh config: ``mode``, ``listen/endpoints``, ``connect/endpoints``, scouting, over an optional file."""
    import zenoh

    if mode not in MODES:
        raise ConfigError(f"zenoh mode {mode!r} is not one of {MODES}")
    listen_l, connect_l = split_endpoints(listen), split_endpoints(connect)
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh config file {str(path)!r} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:  # zenoh raises ZError with the parser's message
            raise ConfigError(f"zenoh config file {str(path)!r} is invalid: {e}") from e
    else:
        conf = zenoh.Config()
    _insert(conf, "mode", mode)
    if listen_l:
        _insert(conf, "listen/endpoints", listen_l)
    if connect_l:
        _insert(conf, "connect/endpoints", connect_l)
    _insert(conf, "scouting/multicast/enabled", bool(multicast))
    return conf


def config_from_settings(settings: Any) -> zenoh.Config:
    """The service's zenoh config from its :class:`nr3d_serve.settings.Settings`.

    Zenoh reassembles each message whole before a callback sees it, up to 1 GiB by default: the service's
    session takes none much over ``max_body_bytes`` (``RX_MAX_KEY``; a lower value in a config file stays).
    A larger one is dropped by zenoh, the link stays up, and its querier gets no reply.
    """
    conf = build_zenoh_config(
        mode=settings.zenoh_mode,
        listen=settings.zenoh_listen,
        connect=settings.zenoh_connect,
        config_file=settings.zenoh_config,
        multicast=settings.zenoh_multicast,
    )
    cap = int(settings.max_body_bytes) + RX_SLACK_BYTES
    try:
        current = int(json.loads(conf.get_json(RX_MAX_KEY)))
    except (ValueError, TypeError):  # unset or unreadable: ours applies
        current = None
    if current is None or current > cap:
        set_key(conf, RX_MAX_KEY, cap)
    return conf


RX_MAX_KEY = "transport/link/rx/max_message_size"
RX_SLACK_BYTES = 64 * 1024  # the key expression, encoding and attachment beside a payload of max_body_bytes


def set_key(conf: zenoh.Config, key: str, value: Any) -> None:
    """Set one config key (``"connect/retry"``, ...) to a JSON-able value; a refusal is a ConfigError."""
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as e:
        raise ConfigError(f"zenoh config: cannot set {key} = {value!r}: {e}") from e


_insert = set_key  # the name the camera client already uses


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open`` with its failure (e.g. an endpoint already in use) as a TransportError."""
    import zenoh

    from nr3d_serve.errors import TransportError

    try:
        return zenoh.open(config)
    except Exception as e:
        raise TransportError(f"cannot open a zenoh session: {e}") from e
