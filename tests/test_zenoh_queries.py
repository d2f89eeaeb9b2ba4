"""The publisher's query side under attack: oversized commands, file-piece floods, escapes from the data dir.

A real `Publisher` (its own zenoh session, listening on a free 127.0.0.1 port, scouting off) on a
temporary data dir, and a second real zenoh session as the querier, both in this process. Every wait
has a deadline (tests/harness/timing.py) and every session is closed, pass or fail.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import pytest

from slopemap.daemon import publisher as publisher_mod
from slopemap.daemon.publisher import KeySpace, Publisher, PublisherSettings, zenoh_config

from harness.net import free_tcp_port
from harness.timing import deadline, wait_for

TOKEN = "queries-token-0123456789abcdef"
PREFIX = "slopemap/qtest"
KEYS = KeySpace(PREFIX)


class Pair:
    """A started Publisher and a querier session connected to it; `close()` closes both."""

    def __init__(self, data: Path, flights: dict[str, dict], *, token: str = TOKEN, on_reprocess=None):
        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.reprocessed: list[str] = []
        self.pub = Publisher(PublisherSettings(PREFIX, listen=(self.endpoint,), command_token=token),
                             data_dir=data, list_flights=lambda: list(flights.values()),
                             on_reprocess=on_reprocess or (lambda fid: self.reprocessed.append(fid) or True)).start()
        import zenoh

        self.session = zenoh.open(zenoh_config(connect=[self.endpoint]))
        wait_for(lambda: self.flights_ok(timeout=1.0), 10, "the querier to reach the publisher")

    def flights_ok(self, timeout: float = 5.0) -> bool:
        return any(r.ok is not None for r in self.session.get(KEYS.flights, timeout=timeout))

    def get(self, selector, timeout: float = 5.0, **kw) -> list:
        return list(self.session.get(selector, timeout=timeout, **kw))

    def close(self) -> None:
        self.session.close()
        self.pub.close()


def row(fid: str, state: str = "done") -> dict:
    return {"id": fid, "state": state, "reason": "", "system_id": 1, "start_ns": 1, "end_ns": 2, "link_losses": 0}


def err_text(reply) -> str:
    assert reply.err is not None, "expected an error reply"
    raw = reply.err.payload.to_bytes()
    try:
        return json.loads(raw)["error"]
    except ValueError:  # zenoh's own error replies (a timeout) are not ours
        return raw.decode(errors="replace")


@pytest.fixture
def pair(tmp_path):
    flight = tmp_path / "data" / "flights" / "F0"
    flight.mkdir(parents=True)
    (flight / "report.json").write_bytes(b'{"rmse_m": 0.02}\n')
    p = Pair(tmp_path / "data", {"F0": row("F0")})
    yield p
    p.close()


# -- 1: commands: size limited and authority checked before anything is parsed ---------------------
def test_a_huge_command_without_a_token_is_refused_at_once_without_being_parsed(pair, monkeypatch):
    parsed = []
    real_loads = json.loads

    def loads(*a, **k):  # counts the publisher's own parses (json is one module for everyone)
        if sys._getframe(1).f_globals.get("__name__") == publisher_mod.__name__:
            parsed.append(len(a[0]))
        return real_loads(*a, **k)

    monkeypatch.setattr(publisher_mod.json, "loads", loads)
    blob = json.dumps({"schema": "slopemap.command/1", "flight": "F0", "pad": "x" * (20 * 2**20)})
    t0 = time.monotonic()
    [reply] = pair.get(KEYS.reprocess, payload=blob, timeout=20)
    took = time.monotonic() - t0
    text = err_text(reply)
    assert "too large" in text and "\n" not in text, text
    assert took < deadline(1.0), took
    # A small request without credentials is refused before its JSON is read, too.
    [reply] = pair.get(KEYS.reprocess, payload=json.dumps({"flight": "F0"}))
    assert "no credentials" in err_text(reply)
    [reply] = pair.get(KEYS.reprocess, payload=json.dumps({"flight": "F0"}), attachment=b"guess-guess-guess")
    assert "wrong credentials" in err_text(reply)
    assert parsed == [] and pair.reprocessed == []
    # The operator's request (token in the attachment) still works, and only then is the JSON read.
    [reply] = pair.get(KEYS.reprocess, payload=json.dumps({"schema": "slopemap.command/1", "flight": "F0"}),
                       attachment=TOKEN.encode())
    assert reply.ok is not None, err_text(reply)
    assert pair.reprocessed == ["F0"] and parsed


def test_payloads_on_metadata_and_piece_queries_are_refused_when_large(pair):
    [reply] = pair.get(KEYS.flights, payload=b"x" * (2 * 2**20))
    assert "too large" in err_text(reply)
    [reply] = pair.get(KEYS.flight_file("F0", "report.json"), attachment=b"y" * (2 * 2**20))
    assert "too large" in err_text(reply)
    assert pair.flights_ok()


# -- 2: fair queues: a flood of file pieces never starves metadata ------------------------------------
def _flood(session, key: str, n: int, replies: list, lock: threading.Lock, done: threading.Event) -> None:
    """`n` parallel 4 MiB piece requests, each counted as ok/busy/other when its reply or timeout comes."""
    import zenoh

    state = {"left": n}

    def on_reply(reply):
        kind = "ok" if reply.ok is not None else ("busy" if "busy" in err_text(reply) else "other")
        with lock:
            replies.append(kind)

    def on_done():
        with lock:
            state["left"] -= 1
            if state["left"] == 0:
                done.set()

    for _ in range(n):
        session.get(zenoh.Selector(key, {"offset": "0", "length": str(4 << 20)}),
                    zenoh.handlers.Callback(on_reply, on_done), timeout=60)


def test_metadata_queries_are_answered_promptly_during_a_flood_of_file_pieces(tmp_path):
    flight = tmp_path / "data" / "flights" / "F0"
    flight.mkdir(parents=True)
    (flight / "cloud.ply").write_bytes(os.urandom(4 << 20))
    pair = Pair(tmp_path / "data", {"F0": row("F0")})
    try:
        pair.pub.publish_result("F0", {"rmse_m": 0.02})
        wait_for(lambda: pair.get(KEYS.flight_result("F0"))[0].ok is not None, 5, "the result")
        replies: list[str] = []
        lock = threading.Lock()
        done = threading.Event()
        _flood(pair.session, KEYS.flight_file("F0", "cloud.ply"), 400, replies, lock, done)
        lat, refused = [], []
        while not done.is_set() and len(lat) < 40:
            for key in (KEYS.flights, KEYS.flight_result("F0"), KEYS.flight_files("F0")):
                t0 = time.monotonic()
                got = pair.get(key, timeout=deadline(5))
                lat.append(time.monotonic() - t0)
                if not got or got[0].ok is None:
                    refused.append((key, err_text(got[0]) if got else "no reply"))
        wait_for(done, 60, "every piece request to be answered")
        assert not refused, refused
        assert len(lat) >= 3 and max(lat) < deadline(1.0), (statistics.median(lat), max(lat))
        with lock:
            counts = {k: replies.count(k) for k in ("ok", "busy", "other")}
        assert sum(counts.values()) == 400 and counts["other"] == 0 and counts["ok"] > 0, counts
        lanes = pair.pub.query_lanes()
        assert lanes["pieces"]["max_in_flight_bytes"] <= lanes["pieces"]["workers"] * publisher_mod.MAX_PIECE_BYTES
        assert pair.flights_ok()
    finally:
        pair.close()


def test_a_slow_command_holds_only_the_commands_lane(tmp_path):
    import zenoh

    entered, release = threading.Event(), threading.Event()

    def slow_reprocess(fid: str) -> bool:
        entered.set()
        release.wait(deadline(10))
        return True

    pair = Pair(tmp_path / "data", {"F0": row("F0")}, on_reprocess=slow_reprocess)
    replies: list = []
    try:
        req = json.dumps({"schema": "slopemap.command/1", "flight": "F0"})
        pair.session.get(KEYS.reprocess, replies.append, payload=req, attachment=TOKEN.encode(),
                         timeout=deadline(20))
        wait_for(entered, 5, "the command to reach the handler")
        for _ in range(5):  # the flight list does not wait behind the command
            t0 = time.monotonic()
            assert pair.flights_ok(timeout=deadline(2)) and time.monotonic() - t0 < deadline(0.5)
        # The commands lane (4 waiting, 2 per peer) refuses more at once instead of queueing them.
        got = [pair.get(KEYS.reprocess, payload=req, attachment=TOKEN.encode(), timeout=deadline(1))
               for _ in range(3)]
        assert any(g and g[0].err is not None and "busy" in err_text(g[0]) for g in got), got
        release.set()
        wait_for(lambda: replies and replies[0].ok is not None, 10, "the slow command's reply")
    finally:
        release.set()
        pair.close()


# -- 3: files confined to known flights inside the data dir -------------------------------------------
@pytest.fixture
def confined(tmp_path):
    data = tmp_path / "data"
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "passwd").write_text("root:x:0:0\n")
    (outside / "shared.bin").write_bytes(b"hard-linked secret")
    flights = data / "flights"
    (flights / "F2").mkdir(parents=True)
    (flights / "F1").symlink_to(outside, target_is_directory=True)
    (flights / "F2" / "good.json").write_text('{"ok": true}')
    (flights / "F2" / "passwd").symlink_to(outside / "passwd")
    os.link(outside / "shared.bin", flights / "F2" / "hard.bin")
    (flights / "F2" / "cloud.ply.tmp").write_text("in progress")
    (flights / "F2" / "map.part").write_text("in progress")
    (flights / "F2" / ".hidden").write_text("hidden")
    (flights / "F9").mkdir()                                 # on disk, unknown to the store
    (flights / "F9" / "good.json").write_text('{"ok": true}')
    p = Pair(data, {"F1": row("F1"), "F2": row("F2")})
    yield p
    p.close()


@pytest.mark.parametrize("flight,name,why", [
    ("F1", "passwd", "link"),                # the flight folder is a symlink out of the data dir
    ("F2", "passwd", "link"),                # the product is a symlink
    ("F2", "hard.bin", "hard link"),         # a second name of a file that lives elsewhere
    ("F2", "cloud.ply.tmp", "write in progress"),
    ("F2", "map.part", "write in progress"),
    ("F2", ".hidden", "hidden"),
    ("F2", "..", "not a file name"),
    ("F9", "good.json", "no flight"),        # a folder the store does not know
])
def test_files_outside_known_flights_or_not_plain_products_are_refused(confined, flight, name, why):
    [reply] = confined.get(KEYS.flight_file(flight, name))
    text = err_text(reply)
    assert why in text and "\n" not in text, text
    assert b"root:" not in reply.err.payload.to_bytes()


def test_the_listing_shows_only_servable_products_and_a_good_one_is_served(confined):
    [reply] = confined.get(KEYS.flight_files("F2"))
    names = [f["name"] for f in json.loads(reply.ok.payload.to_bytes())["files"]]
    assert names == ["good.json"]
    [reply] = confined.get(KEYS.flight_files("F1"))
    assert reply.err is not None or json.loads(reply.ok.payload.to_bytes())["files"] == []
    [reply] = confined.get(KEYS.flight_file("F2", "good.json"))
    assert reply.ok is not None and reply.ok.payload.to_bytes() == b'{"ok": true}'
