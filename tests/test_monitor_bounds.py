"""A hostile or broken site cannot grow an operator's memory without bound.

A site publishing events, results and UAV states for endless new ids took `slopemap monitor` to
669 MB and the dashboard's state.json to 6 MB; `MonitorState` now keeps the latest `MAX_FLIGHTS`
flights (each with its result) and `MAX_UAVS` UAVs, and the view stays as small.
"""

from slopemap.daemon.monitor import MAX_FLIGHTS, MAX_KEYS, MAX_UAVS, MonitorState
from slopemap.daemon.publisher import KeySpace

KEYS = KeySpace("slopemap/north")


def test_endless_flight_and_uav_ids_keep_only_the_latest():
    st = MonitorState(KEYS)
    for i in range(5000):
        fid = f"F{i}"
        st.on_message(KEYS.flight_events(fid), {"flight": fid, "kind": "started", "seq": 1})
        st.on_message(KEYS.flight_result(fid), {"flight": fid, "summary": {"i": i}, "seq": 1})
        st.on_message(KEYS.uav_state(i), {"system_id": i, "seq": 1})
    assert len(st.flights) == MAX_FLIGHTS and "F4999" in st.flights and "F0" not in st.flights
    assert set(st.results) <= set(st.flights) and len(st.results) == MAX_FLIGHTS
    assert len(st.uavs) == MAX_UAVS and "4999" in st.uavs
    assert len(st._last_seq) <= MAX_KEYS
    assert len(st.render()) < 200_000


def test_a_flight_seen_again_is_kept_as_the_newest():
    st = MonitorState(KEYS)
    st.on_message(KEYS.flight_events("KEEP"), {"flight": "KEEP", "kind": "started"})
    for i in range(MAX_FLIGHTS - 1):
        st.on_message(KEYS.flight_events(f"F{i}"), {"flight": f"F{i}", "kind": "started"})
    st.on_message(KEYS.flight_events("KEEP"), {"flight": "KEEP", "kind": "landed"})
    st.on_message(KEYS.flight_events("NEW"), {"flight": "NEW", "kind": "started"})
    assert "KEEP" in st.flights and "F0" not in st.flights


def test_fetch_asks_again_for_a_piece_the_daemon_answered_busy(tmp_path):
    """A daemon whose pieces lane is full answers "busy"; fetch comes back later instead of failing."""
    import hashlib
    import json

    import zenoh

    from slopemap.daemon.monitor import fetch_file
    from slopemap.daemon.publisher import error_payload, zenoh_config

    from harness.net import free_tcp_port

    data = b"the product" * 100
    meta = {"flight": "F1", "name": "dem.tif", "size": len(data), "mtime_ns": 1,
            "sha256": hashlib.sha256(data).hexdigest(), "offset": 0, "length": len(data)}
    asked = []

    def answer(query):
        asked.append(1)
        if len(asked) <= 2:
            query.reply_err(error_payload("busy: 16 pieces queries are waiting, try again"))
        else:
            query.reply(query.key_expr, data, attachment=json.dumps(meta).encode())

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    daemon = zenoh.open(zenoh_config(mode="peer", listen=[ep]))
    try:
        q = daemon.declare_queryable(KEYS.flight_file("F1", "dem.tif"), answer)
        got = fetch_file([ep], "slopemap/north", "F1", "dem.tif", tmp_path)
        assert got.read_bytes() == data and len(asked) == 3
        q.undeclare()
    finally:
        daemon.close()
