"""No session of ours learns other peers' addresses through zenoh's gossip.

With zenoh's default gossip scouting, a peer that connects to the daemon and listens on an endpoint
of its own is announced to every peer-mode operator, which connects to it directly: a link the
daemon's access control never sees, over which the rogue answers the operator's queries (a fake
result, the command token caught in clear) and publishes fake health. `zenoh_config` turns gossip
off for the daemon, the monitor, fetch and the dashboard, so an operator only talks to the
endpoints it was given.
"""

import json
import time

import zenoh

from slopemap.daemon.publisher import zenoh_config

from harness.net import free_tcp_port
from harness.timing import deadline


def _plain(*, mode: str, listen=(), connect=()) -> zenoh.Config:
    """zenoh's own defaults (gossip on), as a third-party peer would run."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


def _linked(a, b_zid, seconds: float) -> float | None:
    """Seconds until session `a` has a direct link to `b_zid`, or None within `seconds`."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        if str(b_zid) in {str(z) for z in a.info.peers_zid()}:
            return time.monotonic() - t0
        time.sleep(0.05)
    return None


def _scenario(ours: bool) -> float | None:
    """Seconds until the operator is linked to the rogue (None: never), the daemon and the operator
    on our `zenoh_config` (`ours`) or on zenoh's defaults."""
    daemon_ep, rogue_ep = f"tcp/127.0.0.1:{free_tcp_port()}", f"tcp/127.0.0.1:{free_tcp_port()}"
    config = zenoh_config if ours else _plain
    daemon = zenoh.open(config(mode="peer", listen=[daemon_ep]))
    rogue = operator = None
    try:
        rogue = zenoh.open(_plain(mode="peer", listen=[rogue_ep], connect=[daemon_ep]))
        assert _linked(daemon, rogue.info.zid(), deadline(10)) is not None, "the rogue never reached the daemon"
        operator = zenoh.open(config(mode="peer", connect=[daemon_ep]))
        assert _linked(operator, daemon.info.zid(), deadline(10)) is not None, "the operator never reached the daemon"
        return _linked(operator, rogue.info.zid(), deadline(3))
    finally:
        for s in (operator, rogue, daemon):
            if s is not None:
                s.close()


def test_with_zenohs_default_gossip_an_operator_is_linked_to_the_rogue():
    """The control: the attack works with zenoh's defaults, so the test below can fail."""
    assert _scenario(ours=False) is not None


def test_our_sessions_never_link_an_operator_to_a_peer_it_was_not_given():
    assert _scenario(ours=True) is None
