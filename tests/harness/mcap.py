"""Reading what the daemon recorded: the JSON messages of one topic across a set of MCAP files."""

import json

from mcap.reader import make_reader


def read_topic(paths, topic):
    """`(log_time_ns, decoded JSON)` for every message on `topic` in `paths`, in time order."""
    out = []
    for p in paths:
        with open(p, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(topics=[topic]):
                out.append((message.log_time, json.loads(message.data)))
    out.sort(key=lambda m: m[0])
    return out
