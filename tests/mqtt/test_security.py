"""Security: off loopback the bridge needs credentials or a TLS client certificate; a broker that
requires credentials refuses a bridge without them at start, with a clear error; the documented ACL holds."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from mqtt_util import Client, make_certs, running_broker, running_daemon

from wosplan.server.config import ServerSettings
from wosplan.server.run import ServeRefusedError, check_mqtt, connect_mqtt

DOCS = Path(__file__).resolve().parents[2] / "docs" / "design" / "mqtt.md"


@pytest.mark.parametrize(
    ("kw", "refused"),
    [
        ({"mqtt": "mqtt://192.0.2.7"}, True),
        ({"mqtt": "mqtt://broker.invalid:1883"}, True),
        ({"mqtt": "mqtt://192.0.2.7", "mqtt_username": "cella"}, True),  # a username alone is no secret
        ({"mqtt": "mqtt://192.0.2.7", "mqtt_username": "cella", "mqtt_password": "s3cret"}, False),
        ({"mqtt": "mqtt://cella:s3cret@192.0.2.7"}, False),
        ({"mqtt": "mqtts://192.0.2.7"}, True),  # TLS hides the traffic but names nobody
        ({"mqtt": "mqtt://192.0.2.7", "mqtt_tls": True}, True),
        # (any readable files: they are read when the bridge connects)
        ({"mqtt": "mqtts://192.0.2.7", "mqtt_cert_file": __file__, "mqtt_key_file": __file__}, False),
        ({"mqtt": "mqtt://192.0.2.7", "mqtt_tls": True, "mqtt_cert_file": __file__}, False),
        ({"mqtt": "mqtt://127.0.0.1:1883"}, False),
        ({"mqtt": "mqtt://localhost"}, False),
    ],
)
def test_off_loopback_the_bridge_needs_credentials_or_a_client_certificate(kw, refused):
    settings = ServerSettings(**kw)
    if refused:
        with pytest.raises(ServeRefusedError, match="without credentials"):
            check_mqtt(settings)
    else:
        opts = check_mqtt(settings)
        assert opts is not None and opts.port in (1883, 8883)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"mqtt": "http://127.0.0.1"}, "not a broker URL"),
        ({"mqtt": "mqtt://127.0.0.1/x"}, "no path"),
        ({"mqtt": "mqtt://127.0.0.1", "mqtt_name": "a/b"}, r"--mqtt-name \(WOSPLAN_MQTT_NAME\) 'a/b'"),
        ({"mqtt": "mqtt://127.0.0.1", "mqtt_name": "+"}, "--mqtt-name"),
        ({"mqtt": "mqtt://127.0.0.1", "mqtt_prefix": "wos/#"}, r"--mqtt-prefix \(WOSPLAN_MQTT_PREFIX\)"),
        # TLS files: only with TLS, readable, a key only with its certificate
        ({"mqtt": "mqtt://127.0.0.1", "mqtt_ca_file": __file__}, "--mqtt-ca-file .* is for TLS"),
        ({"mqtt": "mqtts://127.0.0.1", "mqtt_cert_file": "/nonexistent"}, "'/nonexistent' is not a readable"),
        ({"mqtt": "mqtt://127.0.0.1", "mqtt_tls": True, "mqtt_ca_file": "/none"}, "--mqtt-ca-file"),
        ({"mqtt": "mqtts://127.0.0.1", "mqtt_key_file": __file__}, "give --mqtt-cert-file too"),
        # MQTT options without the broker: no bridge would start
        ({"mqtt_name": "cell-a"}, r"--mqtt-name \(WOSPLAN_MQTT_NAME\) set without --mqtt"),
        ({"mqtt_state_hz": 50.0, "mqtt_tls": True}, "--mqtt-tls .*--mqtt-state-hz .* without --mqtt"),
    ],
)
def test_bad_options_are_refused_naming_the_option(kw, match):
    with pytest.raises(ServeRefusedError, match=match):
        check_mqtt(ServerSettings(**kw))


def test_a_broker_requiring_credentials_refuses_a_bridge_without_them(tmp_path):
    with running_broker(tmp_path, users={"cella": "pw-a"}) as broker:
        settings = ServerSettings(mqtt=broker.url, mqtt_name="cella")
        with pytest.raises(ServeRefusedError, match=r"refused the bridge: Not authorized.*--mqtt-username"):
            connect_mqtt(settings, check_mqtt(settings))
        wrong = ServerSettings(mqtt=broker.url, mqtt_name="cella", mqtt_username="cella", mqtt_password="no")
        with pytest.raises(ServeRefusedError, match=r"refused the bridge.*check the username and password"):
            connect_mqtt(wrong, check_mqtt(wrong))
        right = ServerSettings(
            mqtt=broker.url, mqtt_name="cella", mqtt_username="cella", mqtt_password="pw-a"
        )
        bridge = connect_mqtt(right, check_mqtt(right))
        assert bridge is not None and bridge.connected.is_set()
        bridge.close()


def test_serve_refuses_at_start_before_building_the_cell(tmp_path):
    with running_broker(tmp_path, users={"cella": "pw-a"}) as broker:
        env = {k: v for k, v in os.environ.items() if not k.startswith("WOSPLAN_")}
        env["WOSPLAN_MQTT"] = broker.url
        r = subprocess.run(
            [sys.executable, "-m", "wosplan.cli.main", "serve", "--mqtt-name", "cella", "--port", "0"],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2, (r.stdout, r.stderr)
        assert "refused the bridge: Not authorized" in r.stderr
        assert "serving robots" not in r.stderr  # refused before the cell was built


def _acl_example() -> str:
    m = re.search(r"<!-- acl-example -->\s*```\w*\n(.*?)```", DOCS.read_text(), re.S)
    assert m, "docs/design/mqtt.md has no ACL example block"
    return m.group(1)


def test_the_documented_acl_keeps_a_client_to_one_daemon(tmp_path):
    users = {"cella": "pw-a", "cellb": "pw-b", "alice": "pw-alice"}
    with (
        running_broker(tmp_path / "broker", users=users, acl=_acl_example()) as broker,
        running_daemon(
            tmp_path / "a", "cella", ["fr3"], broker, mqtt_username="cella", mqtt_password="pw-a"
        ) as a,
        running_daemon(
            tmp_path / "b", "cellb", ["ur5"], broker, mqtt_username="cellb", mqtt_password="pw-b"
        ) as b,
    ):
        alice = Client(broker, username="alice", password="pw-alice", name="alice")
        try:
            alice.reply_to = "wos/reply/alice/1"
            alice.topics = [alice.reply_to]
            alice.subscribe(alice.reply_to)
            alice.subscribe("wos/+/+/state")
            # alice may command cella and read its topics
            assert alice.request("cella", "fr3", "get-state")["ok"]
            alice.wait_for(lambda m: m.topic == "wos/cella/fr3/state", "cella's state")
            # the broker refuses her publish to cellb (MQTT 5 PUBACK: not authorised)
            info = alice.publish(
                "wos/cellb/ur5/request", {"id": "x", "type": "stop", "reply_to": alice.reply_to}
            )
            reason = _ack(alice, info.mid)
            assert reason.is_failure and "authori" in str(reason).lower()
            # and nothing of cellb reaches her, though cellb publishes (states and info)
            assert b.bridge.connected.is_set()
            assert alice.request("cella", "fr3", "get-state")["ok"]
            assert not alice.seen(lambda m: m.topic.startswith("wos/cellb/"))
            assert a.bridge.dropped == 0
        finally:
            alice.close()


def _ack(client, mid):
    while True:
        got = client.acks.get(timeout=30)
        if got[0] == mid:
            return got[1]


def test_tls_verifies_the_broker_and_carries_the_bridge(tmp_path):
    ca, crt, key = make_certs(tmp_path / "certs")
    with running_broker(tmp_path / "broker", tls=(ca, crt, key)) as broker:
        assert broker.url.startswith("mqtts://")
        # the system's CAs do not know this broker's: refused at start, naming the reason
        plain = ServerSettings(mqtt=broker.url, mqtt_name="cellt")
        with pytest.raises(ServeRefusedError, match=r"(?i)certificate verify failed"):
            connect_mqtt(plain, check_mqtt(plain))
        with running_daemon(tmp_path / "cell", "cellt", ["ur5"], broker, mqtt_ca_file=str(ca)) as d:
            assert d.bridge.options.tls and d.bridge.connected.is_set()
            # a client verifying the same CA is served through the TLS listener
            listener = Client(broker, tls_ca=str(ca))
            try:
                assert listener.request("cellt", "ur5", "get-state")["ok"]
            finally:
                listener.close()
