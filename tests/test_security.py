"""Safe deployment: identities from mutual TLS, Zenoh access control, TLS beyond loopback.

Every session here is real Zenoh over real TLS on 127.0.0.1, with certificates that
``vscbf certs init`` makes. A forger is a separate session (a session's own puts reach its
own subscribers locally, through no access control).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zenoh
from service_process import free_port, wait_for
from test_telemetry import CTX, Inbox, make_step, query_json
from zenoh_tls import make_certs, tls_conf, tls_session, tls_telemetry

from vscbf_service.config import config_dir, load_config
from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.errors import ConfigError
from vscbf_service.telemetry import Command, TelemetryPublisher
from vscbf_service.telemetry.access import check_zenoh_config
from vscbf_service.telemetry.certs import SERVICE_CN, common_name, init_certs
from vscbf_service.telemetry.commands import NOT_A_COMMAND

WAIT_S = 10.0
SETTLE_S = 0.5  # after the forgers' puts, before the subscriber's inbox is judged


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"))


@contextmanager
def tls_service(certs: Path, port: int, **overrides: Any) -> Iterator[TelemetryPublisher]:
    pub = TelemetryPublisher(tls_telemetry(certs, port, **overrides), config_snapshot={"x": 1}).start()
    try:
        assert pub.wait_ready(WAIT_S), pub.error
        yield pub
    finally:
        assert pub.close(WAIT_S)


# A client, as the dashboards' configurations of ``vscbf certs init`` are: the service
# routes for its clients, so a forger's puts would reach a dashboard through it.
tls_peer = tls_session


def _connected(session: zenoh.Session) -> bool:
    return len(list(session.info.peers_zid())) + len(list(session.info.routers_zid())) > 0


def _forge(session: zenoh.Session, tag: str) -> list[Any]:
    """Everything a forger would try: state, events, a ghost robot, tokens, a fake queryable."""
    session.put("vscbf/ur3/state", json.dumps({"schema": "vscbf.state/1", "forged": tag}))
    session.put("vscbf/ur3/event", json.dumps({"schema": "vscbf.event/1", "kind": "forged", "forged": tag}))
    session.put("vscbf/ghost/state", json.dumps({"schema": "vscbf.state/1", "forged": tag}))
    return [session.liveliness().declare_token("vscbf/ghost/alive"),
            session.liveliness().declare_token(f"vscbf/ur3/forged-{tag}"),
            session.declare_queryable("vscbf/ur3/config", lambda q: q.reply("vscbf/ur3/config", tag))]


def test_forged_publishers_are_denied_over_tls(certs):
    """No certificate, a viewer's, an operator's, or the service's Zenoh ID: nothing forged arrives."""
    port = free_port()
    with tls_service(certs, port, commands_enabled=True, operator_identities=("operator-alice",)) as pub:
        viewer = tls_peer(certs, port, "viewer-bob")
        inbox = Inbox()
        tokens: list[str] = []
        sub = viewer.declare_subscriber("vscbf/**", inbox)
        live = viewer.liveliness().declare_subscriber("vscbf/**", lambda s: tokens.append(str(s.key_expr)),
                                                     history=True)
        # Without a certificate, and with the service's own ID, no connection is made at all
        # (a client's open fails; a peer's opens unconnected).
        for stem, zid in ((None, None), ("viewer-eve", str(pub.zid))):
            with pytest.raises(zenoh.ZError):
                tls_peer(certs, port, stem, zid=zid).close()
        forgers = {
            "nocert": tls_peer(certs, port, None, mode="peer"),
            "viewer": tls_peer(certs, port, "viewer-eve"),
            "operator": tls_peer(certs, port, "operator-alice"),
            "zid": tls_peer(certs, port, "viewer-eve", zid=str(pub.zid), mode="peer"),
        }
        held: list[Any] = []
        try:
            assert wait_for(lambda: _connected(viewer), WAIT_S)
            assert wait_for(lambda: _connected(forgers["viewer"]) and _connected(forgers["operator"]), WAIT_S)
            time.sleep(SETTLE_S)
            assert not _connected(forgers["nocert"]) and not _connected(forgers["zid"])
            for tag, session in forgers.items():
                held += _forge(session, tag)
            time.sleep(SETTLE_S)
            # The real service's messages do arrive, on the same connection.
            assert wait_for(lambda: pub.publish_state(make_step(), CTX)
                            and inbox.count("vscbf/ur3/state") >= 3,
                            WAIT_S)
            pub.publish_event("real", "from the service")
            assert wait_for(lambda: inbox.count("vscbf/ur3/event") >= 1, WAIT_S)
            time.sleep(SETTLE_S)
            payloads = [p for _, _, p, _ in inbox.samples]
            assert not [p for p in payloads if b"forged" in p], payloads
            assert not [k for k, _, _, _ in inbox.samples if k.startswith("vscbf/ghost")]
            assert sorted(set(tokens)) == ["vscbf/ur3/alive"], tokens  # no ghost, no forged token
            replies = query_json(viewer, "vscbf/ur3/config")  # only the service answers
            assert list(replies) == ["vscbf/ur3/config"] and replies["vscbf/ur3/config"]["config"] == {"x": 1}
        finally:
            for entity in held:
                entity.undeclare()
            live.undeclare()
            sub.undeclare()
            for session in (*forgers.values(), viewer):
                session.close()


def test_an_operator_can_stop_pause_resume_and_start_and_a_viewer_cannot(certs):
    port = free_port()
    with tls_service(certs, port, commands_enabled=True, operator_identities=("operator-alice",)) as pub:
        viewer = tls_peer(certs, port, "viewer-bob")
        operator = tls_peer(certs, port, "operator-alice")
        events = Inbox()
        sub = viewer.declare_subscriber("vscbf/ur3/event", events)
        try:
            assert wait_for(lambda: _connected(viewer) and _connected(operator), WAIT_S)
            for word in ("pause", "stop", "start"):  # on the operator's key, with its name: a claim
                viewer.put("vscbf/ur3/cmd/operator-alice", json.dumps(
                    {"schema": "vscbf.cmd/1", "command": word, "sender": "operator-alice"}))
            time.sleep(SETTLE_S)
            # A query on the viewer's connection is answered after its puts were processed.
            status = query_json(viewer, "vscbf/ur3/status")["vscbf/ur3/status"]
            assert status["telemetry"]["commands_received"] == 0
            assert status["telemetry"]["commands_rejected"] == 0
            assert pub.poll_command() is None and not pub.stop_requested

            def send(word: str) -> None:
                operator.put("vscbf/ur3/cmd/operator-alice",
                             json.dumps({"schema": "vscbf.cmd/1", "command": word}))

            send("pause")
            assert wait_for(lambda: pub.counters.commands_received == 1, WAIT_S)
            assert pub.poll_command() is Command.PAUSE
            send("resume")
            assert wait_for(lambda: pub.counters.commands_received == 2, WAIT_S)
            assert pub.poll_command() is Command.RESUME
            send("start")
            assert wait_for(lambda: pub.counters.commands_received == 3, WAIT_S)
            assert pub.poll_command() is Command.START
            send("stop")
            assert wait_for(lambda: pub.stop_requested, WAIT_S)
            assert pub.poll_command() is Command.STOP
            # Each accepted command is an event naming its sender.
            assert wait_for(lambda: events.count("vscbf/ur3/event") >= 4, WAIT_S)
            accepted = [json.loads(p) for _, _, p, _ in events.samples]
            assert [e["data"]["command"] for e in accepted if e["kind"] == "command"] == \
                ["pause", "resume", "start", "stop"]
            assert all(e["data"]["sender"] == "operator-alice" for e in accepted if e["kind"] == "command")
        finally:
            sub.undeclare()
            viewer.close()
            operator.close()


def test_refused_commands_are_one_event_a_second_with_a_count(certs):
    port = free_port()
    with tls_service(certs, port, commands_enabled=True, operator_identities=("operator-alice",)) as pub:
        viewer = tls_peer(certs, port, "viewer-bob")
        operator = tls_peer(certs, port, "operator-alice")
        events = Inbox()
        sub = viewer.declare_subscriber("vscbf/ur3/event", events)
        try:
            assert wait_for(lambda: _connected(viewer) and _connected(operator), WAIT_S)
            t0 = time.monotonic()
            for i in range(500):
                operator.put("vscbf/ur3/cmd/operator-alice", f"launch-{i}")
            assert wait_for(lambda: pub.counters.commands_rejected == 500, WAIT_S)
            elapsed = time.monotonic() - t0
            time.sleep(1.5)  # the last count goes out within a second
            refused = [json.loads(p) for _, _, p, _ in events.samples]
            refused = [e for e in refused if e["kind"] == "commands_refused"]
            assert sum(e["data"]["count"] for e in refused) == 500
            assert len(refused) <= elapsed + 3, (len(refused), elapsed)
            # each report says why and who (the verified identity)
            assert sum(e["data"]["reasons"][NOT_A_COMMAND] for e in refused) == 500
            assert sum(e["data"]["senders"]["operator-alice"] for e in refused) == 500
        finally:
            sub.undeclare()
            viewer.close()
            operator.close()


@pytest.fixture(scope="module")
def two_operators(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CA, the service, operator-alice, operator-bob and viewer-eve."""
    directory = tmp_path_factory.mktemp("certs2")
    init_certs(directory, operators=("alice", "bob"), viewers=("eve",))
    return directory


OPERATORS = ("operator-alice", "operator-bob")
UNAUTHENTICATED = "unauthenticated: commands go on vscbf/ur3/cmd/<identity>"


def _cmd(word: str, **fields: str) -> str:
    return json.dumps({"schema": "vscbf.cmd/1", "command": word, **fields})


def _counts(session: zenoh.Session) -> tuple[int, int]:
    """commands (received, rejected), asked on ``session``'s connection: answered after its puts."""
    telemetry = query_json(session, "vscbf/ur3/status")["vscbf/ur3/status"]["telemetry"]
    return telemetry["commands_received"], telemetry["commands_rejected"]


def test_an_operator_cannot_send_a_command_as_another_operator(two_operators):
    port = free_port()
    with tls_service(two_operators, port, commands_enabled=True, operator_identities=OPERATORS) as pub:
        alice = tls_peer(two_operators, port, "operator-alice")
        bob = tls_peer(two_operators, port, "operator-bob")
        try:
            assert wait_for(lambda: _connected(alice) and _connected(bob), WAIT_S)
            # On bob's key, with bob's name in the payload too: dropped by the access control.
            for word in ("stop", "pause", "start"):
                alice.put("vscbf/ur3/cmd/operator-bob", _cmd(word, sender="operator-bob"))
            assert _counts(alice) == (0, 0)
            assert pub.poll_command() is None and not pub.stop_requested and pub.take_audit() == []
            # bob's own key is bob's: the same command from bob is taken (the key is not dead).
            bob.put("vscbf/ur3/cmd/operator-bob", _cmd("pause"))
            assert wait_for(lambda: pub.counters.commands_received == 1, WAIT_S)
            assert pub.poll_command() is Command.PAUSE
            assert pub.take_audit() == [{"command": "pause", "sender": "operator-bob", "accepted": True}]
        finally:
            alice.close()
            bob.close()


def test_clear_memory_is_taken_only_from_an_operator_on_its_own_key_and_audited(two_operators):
    """The obstacle memory's clear goes through the same access control and audit as the others."""
    port = free_port()
    with tls_service(two_operators, port, commands_enabled=True, operator_identities=OPERATORS) as pub:
        alice = tls_peer(two_operators, port, "operator-alice")
        viewer = tls_peer(two_operators, port, "viewer-eve")
        try:
            assert wait_for(lambda: _connected(alice) and _connected(viewer), WAIT_S)
            # a viewer on an operator's key, an operator on another's: dropped before the service
            viewer.put("vscbf/ur3/cmd/operator-alice", _cmd("clear_memory", sender="operator-alice"))
            alice.put("vscbf/ur3/cmd/operator-bob", _cmd("clear_memory"))
            assert _counts(viewer) == (0, 0) and _counts(alice) == (0, 0)
            # the plain cmd key: refused, never acted on
            viewer.put("vscbf/ur3/cmd", "clear_memory")
            assert _counts(viewer) == (0, 1)
            assert not pub.take_clear_memory()
            # the operator on its own key: taken, once, with its sender in the audit
            alice.put("vscbf/ur3/cmd/operator-alice", _cmd("clear_memory", sender="operator-bob"))
            assert wait_for(lambda: pub.counters.commands_received == 1, WAIT_S)
            assert pub.take_clear_memory() and not pub.take_clear_memory()
            assert pub.poll_command() is None  # neither a pause, a resume nor a start
            audit = pub.take_audit()
            assert {"command": "clear_memory", "sender": "operator-alice", "accepted": True} in audit
            assert [a["count"] for a in audit if not a["accepted"]] == [1]
        finally:
            alice.close()
            viewer.close()


def test_a_command_is_recorded_with_the_identity_of_its_key_whatever_the_payload_claims(two_operators):
    port = free_port()
    with tls_service(two_operators, port, commands_enabled=True, operator_identities=OPERATORS) as pub:
        alice = tls_peer(two_operators, port, "operator-alice")
        viewer = tls_peer(two_operators, port, "viewer-eve")
        events = Inbox()
        sub = viewer.declare_subscriber("vscbf/ur3/event", events)
        try:
            assert wait_for(lambda: _connected(alice) and _connected(viewer), WAIT_S)
            alice.put("vscbf/ur3/cmd/operator-alice", _cmd("pause", sender="operator-bob"))
            assert wait_for(lambda: pub.counters.commands_received == 1, WAIT_S)
            assert pub.poll_command() is Command.PAUSE
            # the service's record (events.jsonl, the journal) and the published event
            assert pub.take_audit() == [{"command": "pause", "sender": "operator-alice", "accepted": True}]
            assert wait_for(lambda: any(e["kind"] == "command" for e in events.json("vscbf/ur3/event")),
                            WAIT_S)
            event = next(e for e in events.json("vscbf/ur3/event") if e["kind"] == "command")
            assert event["data"]["sender"] == "operator-alice"
            assert event["message"] == "received pause from operator-alice"
            assert "operator-bob" not in json.dumps(event)
        finally:
            sub.undeclare()
            alice.close()
            viewer.close()


def test_a_put_on_the_plain_cmd_key_is_refused_and_reported_as_an_event(two_operators):
    port = free_port()
    with tls_service(two_operators, port, commands_enabled=True, operator_identities=OPERATORS) as pub:
        alice = tls_peer(two_operators, port, "operator-alice")
        viewer = tls_peer(two_operators, port, "viewer-eve")
        watcher = tls_peer(two_operators, port, "operator-bob")
        everything = Inbox()
        sub = watcher.declare_subscriber("vscbf/**", everything)
        try:
            assert wait_for(lambda: _connected(alice) and _connected(viewer) and _connected(watcher), WAIT_S)
            time.sleep(SETTLE_S)
            # An operator on the earlier interface, and a viewer: neither is acted on.
            alice.put("vscbf/ur3/cmd", _cmd("stop", sender="operator-alice"))
            assert _counts(alice) == (0, 1)
            t0 = time.monotonic()
            for word in ("stop", "pause", "start") * 100:
                viewer.put("vscbf/ur3/cmd", word)
            assert _counts(viewer) == (0, 301)
            elapsed = time.monotonic() - t0
            assert pub.poll_command() is None and not pub.stop_requested
            time.sleep(1.5)  # the last count goes out within a second
            refused = [e for e in everything.json("vscbf/ur3/event") if e["kind"] == "commands_refused"]
            assert sum(e["data"]["count"] for e in refused) == 301
            assert sum(e["data"]["reasons"][UNAUTHENTICATED] for e in refused) == 301
            assert all(e["data"]["senders"] == {} and e["level"] == "warning" for e in refused)
            assert UNAUTHENTICATED in refused[0]["message"]
            assert len(refused) <= elapsed + 3, (len(refused), elapsed)  # rate-limited
            audit = pub.take_audit()
            assert [a["accepted"] for a in audit] == [False] * len(refused)
            assert sum(a["count"] for a in audit) == 301
            # the service does not pass anyone's commands on to other peers
            assert not [k for k, *_ in everything.samples if "/cmd" in k]
        finally:
            sub.undeclare()
            for session in (alice, viewer, watcher):
                session.close()


def test_a_viewer_cannot_put_on_any_command_key(two_operators):
    port = free_port()
    with tls_service(two_operators, port, commands_enabled=True, operator_identities=OPERATORS) as pub:
        viewer = tls_peer(two_operators, port, "viewer-eve")
        try:
            assert wait_for(lambda: _connected(viewer), WAIT_S)
            for key in ("vscbf/ur3/cmd/operator-alice", "vscbf/ur3/cmd/operator-bob",
                        "vscbf/ur3/cmd/viewer-eve", "vscbf/ur3/cmd/*", "vscbf/ur3/cmd/**",
                        "vscbf/ur3/**", "vscbf/ur3/cmd/operator-alice/x"):
                viewer.put(key, _cmd("stop"))
            assert _counts(viewer) == (0, 0)
            assert pub.poll_command() is None and not pub.stop_requested and pub.take_audit() == []
        finally:
            viewer.close()


def test_an_operator_gets_nothing_through_a_wildcard_key(two_operators):
    """cmd/* names nobody: zenoh's access control allows a put only on a key its rule includes."""
    port = free_port()
    with tls_service(two_operators, port, commands_enabled=True, operator_identities=OPERATORS) as pub:
        alice = tls_peer(two_operators, port, "operator-alice")
        try:
            assert wait_for(lambda: _connected(alice), WAIT_S)
            for key in ("vscbf/ur3/cmd/*", "vscbf/ur3/cmd/**", "vscbf/ur3/**", "vscbf/ur3/cmd/operator-$*"):
                alice.put(key, _cmd("stop"))
            assert _counts(alice) == (0, 0)  # dropped before the service (else refused there)
            assert pub.poll_command() is None and not pub.stop_requested and pub.take_audit() == []
        finally:
            alice.close()


def test_the_config_reply_never_serves_the_operators_or_the_key_paths(certs):
    port = free_port()
    with tls_service(certs, port, commands_enabled=True, operator_identities=("operator-alice",)):
        viewer = tls_peer(certs, port, "viewer-bob")
        try:
            assert wait_for(lambda: _connected(viewer), WAIT_S)
            for leaf in ("config", "status"):
                reply = query_json(viewer, f"vscbf/ur3/{leaf}")[f"vscbf/ur3/{leaf}"]
                text = json.dumps(reply)
                assert "operator-alice" not in text and str(certs) not in text, leaf
                assert "allowed_command_peers" not in text
            assert query_json(viewer, "vscbf/ur3/config")["vscbf/ur3/config"]["telemetry"]["commands_enabled"]
        finally:
            viewer.close()


def test_forged_puts_are_denied_on_loopback_without_tls_and_commands_off():
    port = free_port()
    cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",))
    pub = TelemetryPublisher(cfg).start()

    def plain_peer() -> zenoh.Session:
        return zenoh.open(zenoh.Config.from_json5(json.dumps({
            "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}}})))

    try:
        assert pub.wait_ready(WAIT_S), pub.error
        dashboard, forger = plain_peer(), plain_peer()
        inbox = Inbox()
        sub = dashboard.declare_subscriber("vscbf/**", inbox)
        try:
            assert wait_for(lambda: _connected(dashboard) and _connected(forger), WAIT_S)
            time.sleep(SETTLE_S)
            for i in range(40):
                forger.put("vscbf/ur3/event", json.dumps({"kind": "forged", "i": i}))
                forger.put("vscbf/ghost/state", json.dumps({"forged": i}))
            token = forger.liveliness().declare_token("vscbf/ghost/alive")
            time.sleep(SETTLE_S)
            assert wait_for(lambda: pub.publish_state(make_step(), CTX)
                            and inbox.count("vscbf/ur3/state") >= 3,
                            WAIT_S)
            time.sleep(SETTLE_S)
            assert not [p for _, _, p, _ in inbox.samples if b"forged" in p]
            alive = [str(r.ok.key_expr) for r in dashboard.liveliness().get("vscbf/**", timeout=2.0) if r.ok]
            assert alive == ["vscbf/ur3/alive"], alive
            token.undeclare()
        finally:
            sub.undeclare()
            dashboard.close()
            forger.close()
    finally:
        assert pub.close(WAIT_S)


# --------------------------------------------------------------------------- configuration


@pytest.mark.parametrize("listen", ["tcp/0.0.0.0:7447", "tcp/192.0.2.10:7447", "tcp/[::]:7447",
                                    "tls/0.0.0.0:7447", "udp/0.0.0.0:7447"])
def test_listening_beyond_loopback_without_tls_is_refused(listen):
    with pytest.raises(ConfigError) as info:
        TelemetryConfig.from_mapping({"listen": [listen]}, file="site.toml")
    assert info.value.key == "telemetry.listen" and "without TLS" in str(info.value)


def test_loopback_and_tls_listeners_are_accepted(certs):
    for listen in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447",
                   "unixsock-stream//tmp/z.sock"):
        TelemetryConfig(listen=(listen,))
    cfg = TelemetryConfig.from_mapping({"listen": ["tls/0.0.0.0:7447"], "tls_root_ca": str(certs / "ca.pem"),
                                        "tls_certificate": str(certs / "service.pem"),
                                        "tls_private_key": str(certs / "service.key")})
    check_zenoh_config(cfg)


def test_zid_allow_lists_are_refused_and_commands_need_authentication(certs, tmp_path):
    with pytest.raises(ConfigError) as info:
        TelemetryConfig.from_mapping({"allowed_command_peers": ["a1b2"]}, file="x.toml")
    assert info.value.key == "telemetry.allowed_command_peers" and "operator_identities" in str(info.value)
    with pytest.raises(ConfigError) as info:
        TelemetryConfig(commands_enabled=True, operator_identities=("operator-alice",))
    assert info.value.key == "telemetry.commands_enabled"
    with pytest.raises(ConfigError) as info:
        TelemetryConfig(commands_enabled=True, listen=("tls/127.0.0.1:1",), tls_root_ca="a",
                        tls_certificate="b", tls_private_key="c")
    assert info.value.key == "telemetry.operator_identities"
    with pytest.raises(ConfigError) as info:
        TelemetryConfig(listen=("tls/127.0.0.1:1",), tls_root_ca="a")
    assert info.value.key == "telemetry.tls_certificate"
    # A Zenoh file that sets what the table owns is refused, not silently overridden.
    wide = tmp_path / "wide.json5"
    wide.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    with pytest.raises(ConfigError) as info:
        check_zenoh_config(TelemetryConfig(zenoh_config=str(wide)))
    assert info.value.key == "telemetry.zenoh_config" and "listen/endpoints" in str(info.value)
    # A file without authentication cannot carry commands.
    plain = tmp_path / "plain.json5"
    plain.write_text("{ transport: { link: { tx: { lease: 10000 } } } }")
    with pytest.raises(ConfigError) as info:
        check_zenoh_config(TelemetryConfig(zenoh_config=str(plain), commands_enabled=True,
                                           operator_identities=("alice",)))
    assert info.value.key == "telemetry.commands_enabled"
    users = tmp_path / "users.txt"
    users.write_text("alice:secret\n")
    auth = tmp_path / "auth.json5"
    auth.write_text(json.dumps({"transport": {"auth": {"usrpwd": {"dictionary_file": str(users)}}}}))
    check_zenoh_config(TelemetryConfig(zenoh_config=str(auth), commands_enabled=True,
                                       operator_identities=("alice",)))


def test_the_robot_pc_configuration_ships_with_tls():
    cfg = load_config(config_dir() / "ur3-d435i.toml").telemetry
    assert cfg.listen and all(e.startswith("tls/") for e in cfg.listen)
    assert cfg.tls and cfg.tls_certificate.endswith("service.pem")


def test_a_non_loopback_listener_without_tls_exits_2_naming_the_key(tmp_path):
    path = tmp_path / "site.toml"
    path.write_text(f'extends = "{config_dir() / "sim.toml"}"\n[telemetry]\nlisten = ["tcp/0.0.0.0:7447"]\n')
    out = subprocess.run([sys.executable, "-m", "vscbf_service.cli", "run", "--config", str(path), "--once"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "telemetry.listen" in out.stderr and "site.toml" in out.stderr


def test_certs_init_makes_a_ca_and_certificates_by_role(tmp_path):
    from vscbf_service.cli.app import main

    assert main(["certs", "init", str(tmp_path), "--operator", "alice", "--viewer", "bob",
                 "--san", "192.0.2.10"]) == 0
    assert common_name(tmp_path / "service.pem") == SERVICE_CN
    assert common_name(tmp_path / "operator-alice.pem") == "operator-alice"
    assert common_name(tmp_path / "viewer-bob.pem") == "viewer-bob"
    assert (tmp_path / "ca.key").stat().st_mode & 0o077 == 0
    assert (tmp_path / "operator-alice.key").stat().st_mode & 0o077 == 0
    conf = zenoh.Config.from_file(str(tmp_path / "zenoh-viewer-bob.json5"))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tls/192.0.2.10:7447"]
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((tmp_path / "service.pem").read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "192.0.2.10" in {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)}


@pytest.mark.parametrize(("toml", "key"), [
    ("[service]\nframe_timeout_s = 1e9", "service.frame_timeout_s"),
    ("[service]\nrobot_state_timeout_s = 5.0", "service.robot_state_timeout_s"),
    ('[rtde]\nhost = "192.0.2.10"\nstall_margin_s = 1e9', "rtde.stall_margin_s"),
    ("[robot]\nspeed_limits_rad_s = [100.0, 3.0, 3.0, 6.0, 6.0, 6.0]", "robot.speed_limits_rad_s[0]"),
    ("[loop]\nrate_hz = 1e9", "loop.rate_hz"),
    ("[loop]\nrate_hz = 90.0", "loop.rate_hz"),
    ("[task]\ny_d1_px = [700.0, 100.0]", "task.y_d1_px"),
    ("[task]\ny_d2_px = [100.0, -3.0]", "task.y_d2_px"),
    ("[task]\nmove_tolerance_m = -0.002", "task.move_tolerance_m"),
    ("[task]\nplace_tolerance_m = 0.0", "task.place_tolerance_m"),
    ("[task]\ngoal_px = -1.0", "task.goal_px"),
    ('[filter]\nmode = "off"', "filter.allow_unfiltered"),
])
def test_unbounded_safety_settings_are_refused_at_load_naming_the_key(tmp_path, toml, key):
    path = tmp_path / "site.toml"
    path.write_text(f'extends = "{config_dir() / "ur3-d435i.toml"}"\n{toml}\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert info.value.key == key and str(path) in str(info.value), str(info.value)


def test_a_mock_robot_on_loopback_may_have_a_longer_stall_margin(tmp_path):
    path = tmp_path / "sim.toml"
    path.write_text(f'extends = "{config_dir() / "sim.toml"}"\n[rtde]\nstall_margin_s = 3.0\n')
    assert load_config(path).rtde.stall_margin_s == 3.0


def test_user_password_identities_admit_operators_and_refuse_everyone_else(tmp_path):
    """Zenoh's usrpwd through telemetry.zenoh_config: the user name is the identity."""
    port = free_port()
    users = tmp_path / "users.txt"
    users.write_text("operator-carol:s3cret\nviewer-dan:pw2\n")
    service_file = tmp_path / "zenoh-service.json5"
    service_file.write_text(json.dumps({"transport": {"auth": {"usrpwd": {
        "user": "vscbf-service", "password": "unused", "dictionary_file": str(users)}}}}))
    cfg = TelemetryConfig(listen=(f"tcp/127.0.0.1:{port}",), zenoh_config=str(service_file),
                          commands_enabled=True, operator_identities=("operator-carol",))
    check_zenoh_config(cfg)
    pub = TelemetryPublisher(cfg).start()

    def client(user: str | None, password: str | None) -> zenoh.Session:
        conf: dict[str, Any] = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                "scouting": {"multicast": {"enabled": False}}}
        if user is not None:
            conf["transport"] = {"auth": {"usrpwd": {"user": user, "password": password}}}
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    try:
        assert pub.wait_ready(WAIT_S), pub.error
        for user, password in ((None, None), ("operator-carol", "wrong")):
            with pytest.raises(zenoh.ZError):
                client(user, password).close()
        viewer = client("viewer-dan", "pw2")
        try:
            viewer.put("vscbf/ur3/cmd/operator-carol", "stop")
            status = query_json(viewer, "vscbf/ur3/status")["vscbf/ur3/status"]  # viewers may query
            assert status["telemetry"]["commands_received"] == 0 and not pub.stop_requested
            assert status["telemetry"]["commands_rejected"] == 0
        finally:
            viewer.close()
        operator = client("operator-carol", "s3cret")
        try:
            operator.put("vscbf/ur3/cmd/operator-carol", '{"command": "pause", "sender": "viewer-dan"}')
            assert wait_for(lambda: pub.counters.commands_received == 1, WAIT_S)
            assert pub.poll_command() is Command.PAUSE
            assert pub.take_audit() == [{"command": "pause", "sender": "operator-carol", "accepted": True}]
        finally:
            operator.close()
    finally:
        assert pub.close(WAIT_S)


def test_only_the_service_certificate_can_serve_tls(certs):
    """A viewer's or operator's certificate is a client certificate: it cannot pose as the service."""
    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID

    def usages(stem: str) -> set[Any]:
        cert = x509.load_pem_x509_certificate((certs / f"{stem}.pem").read_bytes())
        return set(cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value)

    assert ExtendedKeyUsageOID.SERVER_AUTH in usages("service")
    for stem in ("viewer-eve", "operator-alice"):
        assert usages(stem) == {ExtendedKeyUsageOID.CLIENT_AUTH}
    # A forger listening with a viewer's certificate: a dashboard that verifies the name refuses it.
    port = free_port()
    conf = tls_conf(certs, port, "viewer-eve", mode="peer")
    conf["connect"] = {"endpoints": []}
    conf["listen"] = {"endpoints": [f"tls/127.0.0.1:{port}"]}
    conf["transport"]["link"]["tls"].update(listen_certificate=str(certs / "viewer-eve.pem"),
                                            listen_private_key=str(certs / "viewer-eve.key"))
    forger = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    try:
        with pytest.raises(zenoh.ZError):
            tls_session(certs, port, "viewer-bob").close()
    finally:
        forger.close()
