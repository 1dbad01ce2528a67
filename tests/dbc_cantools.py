#!/usr/bin/env python3
"""cantools, the field's reference DBC reader, asked about a DBC for
tests/dbc_constructs.rs: reads {"dbc": path, "frames": [[message, hex], ...]}
as JSON on stdin and writes JSON on stdout: {"error": text} if cantools
refuses the file, else {"messages": {name: {id, extended, fd, length,
multiplexed: [signal, ...]}}, "decoded": [{signal: value} or {"error": text}]}
with raw numbers (no value-table choices) and non-finite values as strings."""
import json
import math
import sys

import cantools


def plain(v):
    v = float(v)
    return v if math.isfinite(v) else repr(v)


def main():
    ask = json.load(sys.stdin)
    try:
        db = cantools.database.load_file(ask["dbc"])
    except Exception as e:  # the refusal is the answer
        json.dump({"error": str(e)}, sys.stdout)
        return
    messages = {
        m.name: {
            "id": m.frame_id,
            "extended": m.is_extended_frame,
            "fd": m.is_fd,
            "length": m.length,
            "multiplexed": [s.name for s in m.signals if s.multiplexer_ids],
        }
        for m in db.messages
    }
    decoded = []
    for name, data in ask["frames"]:
        try:
            values = db.get_message_by_name(name).decode(
                bytes.fromhex(data), decode_choices=False)
            decoded.append({k: plain(v) for k, v in values.items()})
        except Exception as e:
            decoded.append({"error": str(e)})
    json.dump({"messages": messages, "decoded": decoded}, sys.stdout)


main()
