"""The service's Zenoh configuration: endpoints, scouting, TLS and the access-control list.

Identities are what the transport authenticates: the common name of a peer's
certificate (mutual TLS, ``telemetry.tls_*``) or its user name (user/password, in
``telemetry.zenoh_config``). Zenoh IDs are never trusted: any peer can claim one.

The access control is always on (default deny), whatever ``commands_enabled`` says:

- every connected peer may subscribe (also to liveliness) and query within
  ``vscbf/**``, and receives what the service sends within ``vscbf/<robot>/**``;
- no peer may put, delete, reply, declare a queryable or a liveliness token there:
  only the service (this session) publishes ``vscbf/<robot>/**``; forged state, events
  or ghost robots are dropped at the service and reach no dashboard;
- with ``commands_enabled``, each identity in ``telemetry.operator_identities`` may put
  on ``vscbf/<robot>/cmd/<identity>``, its own key and no other: the service takes the
  sender from the key, so the sender it records is the one the transport
  authenticated (a payload's claim counts for nothing). Anyone may put on the plain
  ``vscbf/<robot>/cmd`` (an earlier interface): the service never acts on it and
  records it as a refused, unauthenticated command. Puts on command keys are never
  passed on to other peers. With commands off, no put on a command key is admitted.

Gossip scouting is off: the service does not tell peers about each other, so a
dashboard connects to the service only (it cannot be led to a forger's listener).
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

__all__ = ["access_control", "check_zenoh_config", "command_key", "zenoh_config", "zenoh_config_dict"]

#: message kinds the service may send (egress) within vscbf/<robot>/**
_EGRESS_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)
#: message kinds any peer may send in (ingress): subscribe and query, nothing else
_MONITOR_INGRESS_MESSAGES = (
    "declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query",
)
#: the paths of the Zenoh configuration that the [telemetry] table owns (a
#: ``zenoh_config`` file that sets them otherwise is refused, never silently overridden)
_OWNED = ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled",
          "scouting/gossip/enabled", "access_control")


def command_key(cfg: TelemetryConfig, identity: str) -> str:
    """The key expression an operator puts commands on: ``vscbf/<robot>/cmd/<identity>``."""
    return cfg.key(f"cmd/{identity}")


def access_control(cfg: TelemetryConfig) -> dict[str, Any]:
    """The Zenoh 1.x ``access_control`` section (see the module docstring)."""
    scope = [cfg.key("**")]
    rules: list[dict[str, Any]] = [
        {"id": "vscbf-egress", "permission": "allow", "flows": ["egress"],
         "messages": list(_EGRESS_MESSAGES), "key_exprs": scope},
        # vscbf/** (not only this robot's keys): a dashboard's discovery (vscbf/*/state,
        # vscbf/*/alive) is a superset of vscbf/<robot>/**, which a rule on the latter misses
        {"id": "vscbf-monitor-ingress", "permission": "allow", "flows": ["ingress"],
         "messages": list(_MONITOR_INGRESS_MESSAGES), "key_exprs": ["vscbf/**"]},
        # The service routes for its clients: a command (anyone's, on the plain key) must
        # not be passed on to the other peers (deny wins over the egress allow).
        {"id": "vscbf-command-egress", "permission": "deny", "flows": ["egress"],
         "messages": ["put", "delete"], "key_exprs": [cfg.key("cmd"), cfg.key("cmd/**")]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "vscbf-anyone"}]
    policies: list[dict[str, Any]] = [
        {"id": "vscbf-monitors", "rules": ["vscbf-egress", "vscbf-monitor-ingress", "vscbf-command-egress"],
         "subjects": ["vscbf-anyone"]},
    ]
    if cfg.commands_enabled and cfg.operator_identities:
        # The plain key: anyone's put reaches the service, which records it as refused.
        rules.append({"id": "vscbf-unauthenticated-command-ingress", "permission": "allow",
                      "flows": ["ingress"], "messages": ["put"], "key_exprs": [cfg.key("cmd")]})
        policies.append({"id": "vscbf-unauthenticated-commands",
                         "rules": ["vscbf-unauthenticated-command-ingress"], "subjects": ["vscbf-anyone"]})
        for n, identity in enumerate(cfg.operator_identities):
            rule = f"vscbf-command-ingress-{n}"
            rules.append({"id": rule, "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                          "key_exprs": [command_key(cfg, identity)]})
            # Two subjects: within one subject the lists are ANDed (a common name AND a user name).
            subjects += [{"id": f"vscbf-operator-{n}-tls", "cert_common_names": [identity]},
                         {"id": f"vscbf-operator-{n}-usrpwd", "usernames": [identity]}]
            policies.append({"id": f"vscbf-commands-{n}", "rules": [rule],
                             "subjects": [f"vscbf-operator-{n}-tls", f"vscbf-operator-{n}-usrpwd"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _tls(cfg: TelemetryConfig) -> dict[str, Any]:
    return {"root_ca_certificate": cfg.tls_root_ca, "enable_mtls": True,
            "listen_certificate": cfg.tls_certificate, "listen_private_key": cfg.tls_private_key,
            "connect_certificate": cfg.tls_certificate, "connect_private_key": cfg.tls_private_key,
            "verify_name_on_connect": True}


def zenoh_config_dict(cfg: TelemetryConfig) -> dict[str, Any]:
    """What the [telemetry] table sets in the Zenoh configuration, as a JSON-able dict."""
    conf: dict[str, Any] = {
        "mode": cfg.mode,
        "connect": {"endpoints": list(cfg.connect)},
        "scouting": {"multicast": {"enabled": cfg.multicast_scouting}, "gossip": {"enabled": False}},
        "access_control": access_control(cfg),
    }
    if cfg.mode != "client":
        conf["listen"] = {"endpoints": list(cfg.listen)}
    if cfg.tls:
        conf["transport"] = {"link": {"tls": _tls(cfg)}}
    return conf


def _flat(conf: dict[str, Any]) -> dict[str, Any]:
    out = {"mode": conf["mode"], "connect/endpoints": conf["connect"]["endpoints"],
           "scouting/multicast/enabled": conf["scouting"]["multicast"]["enabled"],
           "scouting/gossip/enabled": False, "access_control": conf["access_control"]}
    if "listen" in conf:
        out["listen/endpoints"] = conf["listen"]["endpoints"]
    if "transport" in conf:
        for key, value in conf["transport"]["link"]["tls"].items():
            out[f"transport/link/tls/{key}"] = value
    return out


def zenoh_config(cfg: TelemetryConfig) -> zenoh.Config:
    """A :class:`zenoh.Config` for the service's session (``ConfigError`` if it cannot be built).

    With ``telemetry.zenoh_config``, the file is the base and this table's settings go on
    top; a file that sets one of them (mode, endpoints, scouting, access control)
    differently from Zenoh's default is refused, naming the key.
    """
    import zenoh

    ours = _flat(zenoh_config_dict(cfg))
    try:
        if cfg.zenoh_config:
            conf = zenoh.Config.from_file(cfg.zenoh_config)
            default = zenoh.Config()
            for path in _OWNED:
                if json.loads(conf.get_json(path)) != json.loads(default.get_json(path)):
                    raise ConfigError(f"the file sets {path}; set it in the [telemetry] table instead "
                                      "(the service's endpoints and access control are its own)",
                                      file=cfg.zenoh_config, key="telemetry.zenoh_config")
            if cfg.tls:
                tls = json.loads(conf.get_json("transport/link/tls"))
                if any(v is not None for v in tls.values()):
                    raise ConfigError("the file sets transport/link/tls and telemetry.tls_* are set too: "
                                      "use one of them", file=cfg.zenoh_config, key="telemetry.zenoh_config")
        else:
            conf = zenoh.Config()
        for path, value in ours.items():
            conf.insert_json5(path, json.dumps(value))
    except ConfigError:
        raise
    except Exception as error:  # zenoh's own error type
        raise ConfigError(f"cannot build the Zenoh configuration: {error}",
                          file=cfg.zenoh_config or None, key="telemetry.zenoh_config") from error
    return conf


def check_zenoh_config(cfg: TelemetryConfig) -> None:
    """Build the configuration without opening anything; also: TLS beyond loopback.

    ``ConfigError`` (file and key) if the file is unreadable or sets what the table owns,
    or if an endpoint listens beyond loopback and neither ``telemetry.tls_*`` nor the file
    give a listening certificate with mutual TLS.
    """
    from vscbf_service.config.telemetry import is_loopback_endpoint

    conf = zenoh_config(cfg)
    if cfg.tls:
        return
    tls = json.loads(conf.get_json("transport/link/tls"))
    mtls = bool(tls.get("root_ca_certificate") and tls.get("enable_mtls"))
    usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
    if cfg.commands_enabled and not (mtls or usrpwd.get("dictionary_file")):
        raise ConfigError("commands need authenticated operators, and the file gives neither mutual TLS "
                          "(transport/link/tls) nor user/password (transport/auth/usrpwd/dictionary_file)",
                          file=cfg.zenoh_config or None, key="telemetry.commands_enabled")
    if cfg.mode == "client":
        return
    wide = [e for e in cfg.listen if not is_loopback_endpoint(e)]
    if wide and not (tls.get("listen_certificate") and tls.get("listen_private_key") and mtls):
        raise ConfigError(f"{wide[0]!r} listens beyond this machine, and the file gives no mutual TLS "
                          "(transport/link/tls: root_ca_certificate, listen_certificate, "
                          "listen_private_key, enable_mtls: true)",
                          file=cfg.zenoh_config or None, key="telemetry.listen")
