"""zenoh sessions for this workplace and its deployments: multicast scouting always off.

Only explicit endpoints are used (``tcp/127.0.0.1:PORT`` here); multicast scouting (which
would go to 224.0.0.224) and gossip are disabled in every session, server and client.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh


def zenoh_config(
    *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> zenoh.Config:
    """A zenoh config with multicast scouting off and the given endpoints."""
    if mode not in ("peer", "client"):
        raise ValueError(f"zenoh mode must be peer or client, got {mode!r}")
    if mode == "client" and not connect:
        raise ValueError("a zenoh client needs at least one connect endpoint")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return cfg


def open_session(
    *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> zenoh.Session:
    """Open a session; raises ``RuntimeError`` naming the endpoints when it cannot."""
    try:
        return zenoh.open(zenoh_config(mode=mode, listen=listen, connect=connect))
    except zenoh.ZError as exc:
        raise RuntimeError(
            f"cannot open zenoh {mode} session (listen {list(listen)}, connect {list(connect)}): "
            f"{exc}"
        ) from exc
