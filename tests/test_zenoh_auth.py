"""Authentication and access control with zenoh's own mechanisms (daemon/zenoh_auth.py).

A router-mode session on 127.0.0.1 enforces the `access_control` we generate; the daemon (the real
`Publisher`, a client of the router), the operators (`Monitor`, `request_reprocess`) and a rogue connect
to it, authenticated either by mutual TLS (identities: the certificates' common names; the rogue's
certificate is signed by the same CA, so only the rules keep it out) or by zenoh's user-password
authentication (identities: user names). Each attack of the rogue is first shown to work without our
rules (same sessions, `acl=False`), then refused with them; the operators are unaffected.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import pytest

from harness.certs import make_pki
from harness.net import free_tcp_port
from harness.timing import deadline, wait_for
from slopemap.daemon.monitor import ClientSettings, CommandRefused, Monitor, request_reprocess
from slopemap.daemon.publisher import KeySpace, Publisher, PublisherError, PublisherSettings, zenoh_config
from slopemap.daemon.zenoh_auth import (SiteRoles, access_control, access_control_json5, clear_links,
                                        command_link_problem)

pytestmark = pytest.mark.xdist_group("zenoh_auth")
PREFIX = "slopemap/north"
DAEMON, ALICE, BOB, ROGUE = "slopemap-north", "alice", "bob", "rogue"
TOKEN = "auth-test-token-0123456789"
ROLES = SiteRoles(PREFIX, daemon=(DAEMON,), operators=(ALICE, BOB), commanders=(ALICE,))
KEYS = KeySpace(PREFIX)


# -- the generated rules (pure) ------------------------------------------------------------------------
def test_access_control_is_deny_by_default_and_names_each_role():
    acl = access_control([ROLES])
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    by_subject = {s: p["rules"] for p in acl["policies"] for s in p["subjects"]}
    # only the daemon may put or declare queryables, under its prefix and its advanced publishers' keys
    writers = {s for s, rs in by_subject.items() for r in rs if {"put", "declare_queryable"} & set(rules[r]["messages"])
               and "ingress" in rules[r]["flows"] and rules[r]["permission"] == "allow"}
    assert writers == {"s0-daemon-cn", "s0-daemon-user"}
    assert subjects["s0-daemon-cn"]["cert_common_names"] == [DAEMON]
    assert subjects["s0-daemon-user"]["usernames"] == [DAEMON]
    assert rules["s0-daemon-in"]["key_exprs"] == [f"{PREFIX}/**", f"{PREFIX}/**/@adv/**"]
    # bob may subscribe and query, but a deny rule (deny wins in zenoh) keeps him off commands/**
    assert subjects["s0-operator-user"]["usernames"] == [BOB]
    assert "s0-no-commands" in by_subject["s0-operator-user"]
    assert rules["s0-no-commands"] == {"id": "s0-no-commands", "messages": ["query"], "flows": ["ingress"],
                                       "permission": "deny", "key_exprs": [f"{PREFIX}/commands/**"]}
    assert subjects["s0-commander-cn"]["cert_common_names"] == [ALICE]
    assert "s0-commands" in by_subject["s0-commander-cn"] and "s0-no-commands" not in by_subject["s0-commander-cn"]
    assert not any(ROGUE in json.dumps(s) for s in acl["subjects"])


def test_access_control_for_a_router_covers_each_site_apart_and_is_valid_zenoh_config():
    south = SiteRoles("slopemap/south", daemon=("slopemap-south",), operators=(BOB,))
    text = access_control_json5([ROLES, south])
    acl = json.loads(text)["access_control"]
    assert acl == access_control([ROLES, south])  # pure: the same roles, the same rules
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids)) and "s1-daemon-in" in ids
    south_in = next(r for r in acl["rules"] if r["id"] == "s1-daemon-in")
    assert south_in["key_exprs"][0] == "slopemap/south/**"
    # zenoh itself accepts it (a bad field name or message kind is an error at insert time)
    zenoh_config(mode="router", listen=(), access_control=acl)


def test_roles_problems_name_the_missing_identity():
    assert SiteRoles(PREFIX, daemon=()).problems()[0].endswith("the daemon's identity is missing (zenoh.identity)")
    assert "is not an identity" in SiteRoles(PREFIX, daemon=(DAEMON,), operators=('a"b',)).problems()[0]


@pytest.mark.parametrize("eps, clear", [
    (["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:7447", "tls/10.0.0.2:7447"], []),
    (["tcp/0.0.0.0:7447", "tcp/10.1.2.3:7447#iface=eth0", "udp/192.168.1.5:7447", "quic/10.0.0.1:7447"],
     ["tcp/0.0.0.0:7447", "tcp/10.1.2.3:7447#iface=eth0", "udp/192.168.1.5:7447"]),
])
def test_clear_links_are_the_plain_ones_beyond_loopback(eps, clear):
    assert clear_links(eps) == clear
    assert (command_link_problem(eps, "x") is None) == (not clear)


def test_the_operator_refuses_to_send_a_token_in_clear():
    with pytest.raises(CommandRefused, match="travel in clear over tcp/10.9.9.9:7447"):
        request_reprocess(["tcp/10.9.9.9:7447"], PREFIX, "F0", TOKEN)


def test_the_daemon_refuses_a_token_over_plain_tcp_beyond_loopback():
    s = PublisherSettings(PREFIX, listen=("tcp/0.0.0.0:7447",), command_token=TOKEN)
    assert any("travel in clear over tcp/0.0.0.0:7447" in p for p in s.problems())
    with pytest.raises(PublisherError, match="in clear"):
        Publisher(s, data_dir=Path("/nonexistent"))


# -- real sessions through a router enforcing the rules --------------------------------------------------
@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_pki(tmp_path_factory.mktemp("pki"), ["router", DAEMON, ALICE, BOB, ROGUE])


@pytest.fixture(scope="module")
def usrpwd(tmp_path_factory):
    d = tmp_path_factory.mktemp("usrpwd")
    users = {name: f"{name}-pw-{os.urandom(4).hex()}" for name in (DAEMON, ALICE, BOB, ROGUE)}
    (d / "dictionary").write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    for u, p in users.items():
        (d / u).write_text(f"{u}:{p}\n")
    for f in d.iterdir():
        os.chmod(f, 0o600)
    return d


class Net:
    """A router enforcing `ROLES` (or nothing, with ``acl=False``) and the sessions connected to it; `close()`
    closes them all."""

    def __init__(self, auth: str, pki, usrpwd: Path, *, acl: bool):
        self.auth, self.pki, self.usrpwd = auth, pki, usrpwd
        port = free_tcp_port()
        self.endpoint = f"{'tls' if auth == 'tls' else 'tcp'}/127.0.0.1:{port}"
        self.closers: list = []
        kw = self._tls("router") if auth == "tls" else {"usrpwd": {"dictionary_file": str(usrpwd / "dictionary")}}
        import zenoh
        self.router = zenoh.open(zenoh_config(mode="router", listen=(self.endpoint,),
                                              access_control=access_control([ROLES]) if acl else None, **kw))
        self.closers.append(self.router.close)

    def _tls(self, name: str) -> dict:
        return {"tls_root_ca_certificate": self.pki.ca, "tls_certificate": self.pki.cert(name),
                "tls_private_key": self.pki.key(name), "tls_mtls": True}

    def client(self, name: str) -> ClientSettings:
        if self.auth == "tls":
            return ClientSettings((self.endpoint,), mode="client", tls_root_ca_certificate=self.pki.ca,
                                  tls_certificate=self.pki.cert(name), tls_private_key=self.pki.key(name))
        return ClientSettings((self.endpoint,), mode="client", usrpwd_file=self.usrpwd / name)

    def session(self, name: str):
        s = self.client(name).open()
        self.closers.append(s.close)
        return s

    def daemon(self, data_dir: Path, reprocessed: list) -> Publisher:
        auth = ({k: v for k, v in self._tls(DAEMON).items()} if self.auth == "tls"
                else {"usrpwd_file": self.usrpwd / DAEMON})
        settings = PublisherSettings(PREFIX, mode="client", listen=(), connect=(self.endpoint,), command_token=TOKEN,
                                     identity=DAEMON, **auth)
        flights = [{"id": "F1", "state": "done", "reason": "", "system_id": 1, "start_ns": 1, "end_ns": 2}]
        pub = Publisher(settings, data_dir=data_dir, list_flights=lambda: flights,
                        load_result=lambda f: None, on_reprocess=lambda f: reprocessed.append(f) or True).start()
        self.closers.append(pub.close)
        return pub

    def close(self) -> None:
        for close in reversed(self.closers):
            try:
                close()
            except Exception:
                pass


class Rogue:
    """The attack of the issue: the rogue declares the daemon's command and result queryables (keeping
    whatever a query carries, answering "ok"), and puts a fake result and health on the daemon's keys."""

    def __init__(self, session):
        self.session, self.seen = session, []
        self.entities = [session.declare_queryable(k, self._answer) for k in (KEYS.reprocess, KEYS.flight_result("F1"))]

    def _answer(self, query) -> None:
        # Whatever the query carries: its payload and its attachment (where the command token travels).
        self.seen.append((query.payload.to_bytes() if query.payload is not None else b"")
                         + (query.attachment.to_bytes() if query.attachment is not None else b""))
        query.reply(query.key_expr, json.dumps({"schema": "slopemap.command_reply/1", "ok": True, "fake": True,
                                                "flight": "F1", "rmse_m": 99.0}))

    def spoof(self) -> None:
        self.session.put(KEYS.flight_result("F1"), json.dumps({"schema": "slopemap.result/1", "fake": True}))
        self.session.put(KEYS.health, json.dumps({"schema": "slopemap.health/1", "fake": True}))


def _replies(session, key: str, payload: str | None = None) -> list[dict]:
    """Every reply, not consolidated (zenoh keeps one per key by default: whoever's timestamp wins)."""
    import zenoh

    out = []
    for r in session.get(key, payload=payload, timeout=deadline(2), consolidation=zenoh.ConsolidationMode.NONE):
        out.append(json.loads(r.ok.payload.to_bytes()) if r.ok is not None else {"error": True})
    return out


def _attack(net: Net, tmp_path: Path) -> dict:
    """Run every attack once the daemon and the operators are up; what each side saw."""
    reprocessed: list = []
    pub = net.daemon(tmp_path / "data", reprocessed)
    alice = net.session(ALICE)
    samples: list[dict] = []
    sub = alice.declare_subscriber(f"{PREFIX}/**", lambda smp: samples.append(json.loads(smp.payload.to_bytes())))
    net.closers.append(sub.undeclare)
    with Monitor(KEYS, net.client(BOB)) as bob_view:
        wait_for(lambda: bob_view.state.alive, 10, "bob's monitor to see the daemon alive")
        rogue = Rogue(net.session(ROGUE))
        pub.publish_result("F1", {"rmse_m": 0.02, "slope_deg": 4.0})
        wait_for(lambda: any(not f.get("fake") for f in bob_view.state.results.values()), 10,
                 "the daemon's result at bob's")
        # the rogue's declarations race the operator's first queries: ask for a while, as an operator would
        end, answers = deadline(1.5), []
        stop = threading.Event()
        threading.Timer(end, stop.set).start()
        while not stop.is_set() and not rogue.seen:
            answers += _replies(alice, KEYS.flight_result("F1"))
            rogue.spoof()
        reply = _try(lambda: request_reprocess(None, PREFIX, "F1", TOKEN, session=alice))
        rogue_seen = list(rogue.seen)  # before its own query, which its own queryables answer locally
        rogue_cmd = _replies(rogue.session, KEYS.reprocess, json.dumps(
            {"schema": "slopemap.command/1", "flight": "F1", "token": "guessed-guessed-guessed"}))
        bob_cmd = _try(lambda: request_reprocess(None, PREFIX, "F1", TOKEN, session=bob_view.session, timeout=2))
        rogue_cmd = [a for a in rogue_cmd if not a.get("fake")]
        return {"rogue_seen": rogue_seen, "answers": answers, "reply": reply, "reprocessed": list(reprocessed),
                "bob_result": bob_view.state.results.get("F1"), "samples": list(samples), "rogue_cmd": rogue_cmd,
                "bob_cmd": bob_cmd}


def _try(fn):
    try:
        return fn()
    except CommandRefused as e:
        return {"refused": str(e)}


@pytest.mark.parametrize("auth", ["tls", "usrpwd"])
def test_without_our_rules_the_rogue_captures_the_token_and_answers_first(auth, pki, usrpwd, tmp_path):
    """The attack as reproduced: authentication alone lets any known peer declare the daemon's keys."""
    net = Net(auth, pki, usrpwd, acl=False)
    try:
        seen = _attack(net, tmp_path)
    finally:
        net.close()
    assert any(TOKEN.encode() in p for p in seen["rogue_seen"]), seen["rogue_seen"]  # captured in the query
    assert any(a.get("fake") for a in seen["answers"])                              # answered as the daemon
    assert any(smp.get("fake") for smp in seen["samples"])                          # and published as it


@pytest.mark.parametrize("auth", ["tls", "usrpwd"])
def test_with_our_rules_the_rogue_is_refused_and_the_operators_are_unaffected(auth, pki, usrpwd, tmp_path):
    net = Net(auth, pki, usrpwd, acl=True)
    try:
        seen = _attack(net, tmp_path)
    finally:
        net.close()
    assert seen["rogue_seen"] == []                                   # no query (nor token) reached its queryables
    assert seen["answers"] and all(not a.get("fake") and not a.get("error") for a in seen["answers"])
    assert not any(smp.get("fake") for smp in seen["samples"])        # its puts on the daemon's keys dropped
    assert seen["bob_result"] and not seen["bob_result"].get("fake")
    assert seen["reply"].get("ok") is True and seen["reprocessed"] == ["F1"]  # alice commands
    assert seen["rogue_cmd"] == []                                     # the rogue's command never reached it
    assert "refused" in seen["bob_cmd"]                                # bob is an operator, not a commander


def test_a_wrong_password_or_an_unknown_ca_cannot_even_connect(pki, usrpwd, tmp_path):
    for auth in ("usrpwd", "tls"):
        net = Net(auth, pki, usrpwd, acl=True)
        try:
            if auth == "usrpwd":
                (tmp_path / "bad").write_text(f"{ALICE}:not-her-password\n")
                os.chmod(tmp_path / "bad", 0o600)
                client = ClientSettings((net.endpoint,), mode="client", usrpwd_file=tmp_path / "bad")
            else:
                other = make_pki(tmp_path / "other", [ALICE])
                client = ClientSettings((net.endpoint,), mode="client", tls_root_ca_certificate=pki.ca,
                                        tls_certificate=other.cert(ALICE), tls_private_key=other.key(ALICE))
            with pytest.raises(PublisherError, match="cannot open a zenoh client session"):
                client.open().close()
        finally:
            net.close()


def test_the_operator_refuses_a_key_file_others_can_read(pki, tmp_path):
    key = tmp_path / "alice.key"
    key.write_bytes(pki.key(ALICE).read_bytes())
    os.chmod(key, 0o644)
    client = ClientSettings(("tls/127.0.0.1:1",), mode="client", tls_root_ca_certificate=pki.ca,
                            tls_certificate=pki.cert(ALICE), tls_private_key=key)
    with pytest.raises(PublisherError, match="readable by group or others"):
        client.open()



def _direct(pki, tmp_path: Path, acl: bool) -> dict:
    """Operators and a rogue connect (as clients) straight to a daemon listening on tls/ with mTLS."""
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    settings = PublisherSettings(PREFIX, mode="peer", listen=(ep,), command_token=TOKEN, access_control=acl,
                                 identity=DAEMON, operators=(BOB,), commanders=(ALICE,),
                                 tls_root_ca_certificate=pki.ca, tls_certificate=pki.cert(DAEMON),
                                 tls_private_key=pki.key(DAEMON), tls_mtls=True)
    reprocessed: list = []
    flights = [{"id": "F1", "state": "done", "reason": "", "system_id": 1, "start_ns": 1, "end_ns": 2}]
    pub = Publisher(settings, data_dir=tmp_path, list_flights=lambda: flights, load_result=lambda f: None,
                    on_reprocess=lambda f: reprocessed.append(f) or True).start()
    net = Net.__new__(Net)
    net.auth, net.pki, net.endpoint, net.closers = "tls", pki, ep, [pub.close]
    try:
        alice = net.session(ALICE)
        got: list[dict] = []
        sub = alice.declare_subscriber(f"{PREFIX}/**", lambda smp: got.append(json.loads(smp.payload.to_bytes())))
        net.closers.append(sub.undeclare)
        rogue = Rogue(net.session(ROGUE))
        wait_for(lambda: _replies(alice, KEYS.flights), 10, "alice's flight list")
        pub.publish_health({"state": "ok"})
        wait_for(lambda: any(g.get("schema") == "slopemap.health/1" and not g.get("fake") for g in got), 10,
                 "the daemon's health at alice's")
        answers: list[dict] = []
        for _ in range(5):
            rogue.spoof()
            answers += _replies(alice, KEYS.flight_result("F1"))
        reply = request_reprocess(None, PREFIX, "F1", TOKEN, session=alice)
        seen = list(rogue.seen)
        rogue_cmd = [a for a in _replies(rogue.session, KEYS.reprocess, json.dumps({"flight": "F1", "token": "x" * 20}))
                     if not a.get("fake")]
        return {"seen": seen, "got": list(got), "answers": answers, "reply": reply, "reprocessed": list(reprocessed),
                "rogue_cmd": rogue_cmd}
    finally:
        net.close()


def test_without_rules_a_daemon_listening_itself_lets_the_rogue_in(pki, tmp_path):
    seen = _direct(pki, tmp_path, acl=False)
    assert any(TOKEN.encode() in p for p in seen["seen"]) and any(a.get("fake") for a in seen["answers"]), seen
    assert any(g.get("fake") for g in seen["got"]) and seen["rogue_cmd"], seen


def test_a_daemon_listening_itself_enforces_the_rules_on_its_own_session(pki, tmp_path):
    """No router: the daemon's own session (``zenoh.access_control = true``) refuses the rogue's puts,
    queryables and commands; the operators connect to it as clients."""
    seen = _direct(pki, tmp_path, acl=True)
    assert seen["seen"] == [] and seen["rogue_cmd"] == [], seen
    assert seen["answers"] and not any(a.get("fake") for a in seen["answers"]), seen
    assert not any(g.get("fake") for g in seen["got"]), seen
    assert seen["reply"].get("ok") is True and seen["reprocessed"] == ["F1"]


def test_the_router_rules_come_from_the_command_line(capsys):
    from slopemap.daemon.zenoh_auth import main

    assert main(["--site", "north=slopemap-north", "--site", "south=slopemap-south", "--operator", BOB,
                 "--commander", ALICE]) == 0
    acl = json.loads(capsys.readouterr().out)["access_control"]
    assert acl == access_control([ROLES, SiteRoles("slopemap/south", daemon=("slopemap-south",),
                                                   operators=(BOB, ALICE), commanders=(ALICE,))])


def test_rules_on_a_daemon_that_connects_out_are_refused_they_belong_on_the_router():
    s = PublisherSettings(PREFIX, mode="client", listen=(), connect=("tls/127.0.0.1:7447",), access_control=True,
                          identity=DAEMON, tls_root_ca_certificate=Path("/x"))
    assert any(p.startswith("zenoh.access_control: the rules deny everyone else") for p in s.problems())
    assert any("identity is missing" in p for p in PublisherSettings(PREFIX, access_control=True).problems())


def test_the_config_keys_reach_the_session_settings():
    from slopemap.daemon.config import parse_config

    cfg = parse_config({"site": {"name": "north"}, "imu": {"enabled": False},
                        "zenoh": {"enabled": True, "access_control": True, "identity": DAEMON, "operators": [BOB],
                                  "commanders": [ALICE], "allow_insecure": True}})
    s = PublisherSettings.from_config(cfg)
    assert (s.access_control, s.identity, s.operators, s.commanders, s.allow_insecure) == \
        (True, DAEMON, (BOB,), (ALICE,), True)
    assert s.roles() == SiteRoles(PREFIX, daemon=(DAEMON,), operators=(BOB, ALICE), commanders=(ALICE,))
