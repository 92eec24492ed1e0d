"""The service's Zenoh configuration: endpoints, scouting and the access-control list."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from vscbf_service.config.telemetry import TelemetryConfig

if TYPE_CHECKING:
    import zenoh

__all__ = ["access_control", "zenoh_config", "zenoh_config_dict"]

#: message kinds the robot may send (egress) within vscbf/<robot>/**
_EGRESS_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)
#: message kinds any peer may send in (ingress): subscribe and query, nothing else
_MONITOR_INGRESS_MESSAGES = (
    "declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query",
)


def access_control(cfg: TelemetryConfig) -> dict[str, Any] | None:
    """The Zenoh 1.x ``access_control`` section, or None when commands are off.

    Default deny, then three allow rules:

    - ``vscbf-egress``: everything the service sends within ``vscbf/<robot>/**``;
    - ``vscbf-monitor-ingress``: any peer may subscribe (also to liveliness) and query
      within ``vscbf/<robot>/**``;
    - ``vscbf-command-ingress``: ``put`` on ``vscbf/<robot>/cmd``, only for the subject
      ``vscbf-command-peers``, the Zenoh IDs in ``allowed_command_peers``.

    Zenoh IDs are not authenticated: anyone who can reach the endpoint can claim an ID.
    Combine with ``listen`` on a trusted interface, or add TLS/user-password
    authentication and subjects on ``cert_common_names``/``usernames`` in a Zenoh
    config of your own.
    """
    if not cfg.commands_enabled:
        return None
    scope = [cfg.key("**")]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "vscbf-egress", "permission": "allow", "flows": ["egress"],
             "messages": list(_EGRESS_MESSAGES), "key_exprs": scope},
            {"id": "vscbf-monitor-ingress", "permission": "allow", "flows": ["ingress"],
             "messages": list(_MONITOR_INGRESS_MESSAGES), "key_exprs": scope},
            {"id": "vscbf-command-ingress", "permission": "allow", "flows": ["ingress"],
             "messages": ["put"], "key_exprs": [cfg.key("cmd")]},
        ],
        "subjects": [
            {"id": "vscbf-anyone"},
            {"id": "vscbf-command-peers", "zids": list(cfg.allowed_command_peers)},
        ],
        "policies": [
            {"id": "vscbf-monitors", "rules": ["vscbf-egress", "vscbf-monitor-ingress"],
             "subjects": ["vscbf-anyone"]},
            {"id": "vscbf-commands", "rules": ["vscbf-command-ingress"],
             "subjects": ["vscbf-command-peers"]},
        ],
    }

def zenoh_config_dict(cfg: TelemetryConfig) -> dict[str, Any]:
    """The service's Zenoh configuration as a JSON-able dict (what :func:`zenoh_config` loads)."""
    conf: dict[str, Any] = {
        "mode": cfg.mode,
        "connect": {"endpoints": list(cfg.connect)},
        "scouting": {"multicast": {"enabled": cfg.multicast_scouting}},
    }
    if cfg.mode != "client":
        conf["listen"] = {"endpoints": list(cfg.listen)}
    acl = access_control(cfg)
    if acl is not None:
        conf["access_control"] = acl
    return conf

def zenoh_config(cfg: TelemetryConfig) -> zenoh.Config:
    """A :class:`zenoh.Config` for the service's session."""
    import zenoh

    return zenoh.Config.from_json5(json.dumps(zenoh_config_dict(cfg)))
