"""A Zenoh peer or router in its own process, for the outage test: listens on one explicit endpoint
(multicast scouting off), subscribes to ``companion/**`` and appends every event it hears to a JSON
lines file, flushed line by line (so a SIGKILL loses nothing that was written).

    python zenoh_peer_proc.py --listen tcp/127.0.0.1:PORT --mode peer|router --out FILE
                              [--after SEQ]

Each line: ``{"via": "sub", "key": ..., "rec": <the event record>}``. Like a ground station that keeps
what it received, it fills a gap in ``seq`` (the first event heard is not ``after + 1``, or one was
skipped) by asking ``companion/<vehicle>/events?after=LAST`` and writes those records with
``"via": "query"``; ``--after`` is the last seq it already has (its predecessor's store). Prints
``ready`` once the subscriber is declared; ends on SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
from typing import Any

import zenoh


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", required=True)
    ap.add_argument("--mode", choices=("peer", "router"), default="peer")
    ap.add_argument("--out", required=True)
    ap.add_argument("--after", type=int, default=0)
    args = ap.parse_args()

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(args.mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([args.listen]))
    c.insert_json5("connect/endpoints", "[]")
    session = zenoh.open(c)
    q: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
    stop = [False]

    def on_signal(*_: Any) -> None:
        stop[0] = True
        q.put(None)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    sub = session.declare_subscriber("companion/**", lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
    last = args.after
    with open(args.out, "a", encoding="utf-8") as out:

        def write(d: dict[str, Any]) -> None:
            out.write(json.dumps(d, separators=(",", ":")) + "\n")
            out.flush()

        print("ready", flush=True)
        while not stop[0]:
            item = q.get()
            if item is None:
                continue
            key, raw = item
            if "/event/" not in key:
                continue  # the wrench stream
            rec = json.loads(raw)
            seq = int(rec["seq"])
            if seq > last + 1:
                # a gap: what this subscriber missed, from the daemon's journal (Zenoh threads stay free:
                # the query runs here, in the main thread)
                vehicle = key.split("/")[1]
                for r in session.get(f"companion/{vehicle}/events?after={last}", timeout=5.0):
                    if r.ok is None:
                        continue
                    for old in json.loads(r.ok.payload.to_bytes())["events"]:
                        if last < int(old["seq"]) < seq:
                            write({"via": "query", "key": f"companion/{vehicle}/event/{old['type']}", "rec": old})
            write({"via": "sub", "key": key, "rec": rec})
            last = max(last, seq)
    sub.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
