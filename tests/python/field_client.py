#!/usr/bin/env python3
"""A coloc field client in Python, with nothing but the stock `eclipse-zenoh` package.

It plays a phone for one field agent (`coloc-agent --site SITE --id ID --transport zenoh`):
publishes JSON sensor batches on coloc/<site>/<id>/sensors and prints the agent's JSON
estimates (coloc/<site>/<id>/estimate). The message formats are in transport/proto/schemas/.

    python3 tests/python/field_client.py --connect tcp/127.0.0.1:7447 --site demo --agent 1 \
        --anchor-tag 1

With --check (start it before the agent, so that it sees the agent's Hello) it is the contract
test that `cargo test` runs when COLOC_PYTHON names a Python
with eclipse-zenoh and jsonschema (`.ci/run` makes that venv): besides valid batches it sends
garbage, a wrong version, a truncated message and a NaN sample, and requires that each is
counted under its reason on the agent's status within 2 s, that the next valid batch is
answered, and that every JSON message it sees validates against its schema.
"""

import argparse
import json
import math
import pathlib
import queue
import sys
import time

import zenoh

SCHEMAS = pathlib.Path(__file__).resolve().parents[2] / "transport" / "proto" / "schemas"


def batch(agent, seq, anchor_tag, stamp_ns):
    """Half a second of a phone lying still, hearing one anchor."""
    accel = [
        {"stamp_ns": stamp_ns - 500_000_000 + i * 20_000_000, "accel_mps2": [0.0, 0.0, 9.81]}
        for i in range(1, 26)
    ]
    return {
        "type": "sensors",
        "version": 1,
        "agent": agent,
        "seq": seq,
        "sent_ns": time.time_ns(),
        "batch": {
            "stamp_ns": stamp_ns,
            "accel": accel,
            "mag": [],
            "rfid": [{"stamp_ns": stamp_ns - 100_000_000, "tag": anchor_tag, "rss_dbm": [-55.0, None]}],
            "ranges": [],
        },
    }


class Agent:
    """One agent's topics: a JSON publisher for its sensors, a queue of what it says."""

    def __init__(self, session, site, agent):
        self.prefix = f"coloc/{site}/{agent}"
        self.inbox = queue.Queue()
        self.sensors = session.declare_publisher(
            f"{self.prefix}/sensors", encoding=zenoh.Encoding.APPLICATION_JSON
        )
        self.sub = session.declare_subscriber(f"{self.prefix}/*", self._on_sample)

    def _on_sample(self, sample):
        key = str(sample.key_expr)
        # Our own batches; and summaries, which agents exchange in the binary envelope.
        if key.endswith(("/sensors", "/belief")):
            return
        self.inbox.put((key, str(sample.encoding), bytes(sample.payload.to_bytes())))

    def send(self, payload: bytes):
        self.sensors.put(payload)

    def messages(self, timeout_s):
        """Yields (key, encoding, decoded JSON or None) until `timeout_s` passes."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                key, encoding, payload = self.inbox.get(timeout=left)
            except queue.Empty:
                return
            try:
                yield key, encoding, json.loads(payload)
            except ValueError:
                yield key, encoding, None


class Checker:
    """Validates every JSON message against its schema, by its `type`."""

    def __init__(self, schemas):
        import jsonschema

        self.validators = {}
        for path in sorted(schemas.glob("*.schema.json")):
            schema = json.loads(path.read_text())
            jsonschema.Draft202012Validator.check_schema(schema)
            self.validators[path.name.split(".")[0]] = jsonschema.Draft202012Validator(schema)
        self.seen = {}

    def check(self, message, where):
        kind = message.get("type")
        if kind not in self.validators:
            raise SystemExit(f"{where}: no schema for a message of type {kind!r}")
        errors = sorted(self.validators[kind].iter_errors(message), key=str)
        if errors:
            raise SystemExit(f"{where}: {kind} message does not validate: {errors[0].message}")
        self.seen[kind] = self.seen.get(kind, 0) + 1


def open_session(connect, listen):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen or ["tcp/127.0.0.1:0"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def first_estimate(agent, args, checker, seq):
    """Sends a batch every 0.2 s until one is answered; returns the next seq."""
    deadline = time.monotonic() + args.timeout_s
    while time.monotonic() < deadline:
        b = batch(args.agent, seq, args.anchor_tag, time.time_ns())
        if checker:
            checker.check(b, "sent batch")
        agent.send(json.dumps(b).encode())
        seq += 1
        for key, encoding, m in agent.messages(0.2):
            if checker and m is not None:
                checker.check(m, key)
            if m is not None and m["type"] == "estimate":
                return seq, m
    raise SystemExit(f"no estimate from {agent.prefix} within {args.timeout_s} s")


def check_bad_input(agent, args, checker, seq):
    """Bad messages are counted by reason within 2 s; the next valid batch is answered."""
    good = batch(args.agent, seq, args.anchor_tag, time.time_ns())
    text = json.dumps(good)
    nan = batch(args.agent, seq, args.anchor_tag, time.time_ns())
    nan["batch"]["accel"][0]["accel_mps2"][0] = float("nan")
    bad = {
        "not-coloc": b"\x00\x01 certainly not a coloc message",
        "unsupported-version": text.replace('"version": 1', '"version": 99').encode(),
        "truncated": text[: len(text) // 2].encode(),
        "non-finite": json.dumps(nan).encode(),  # Python writes NaN, which is not JSON
    }
    for payload in bad.values():
        agent.send(payload)
    after = batch(args.agent, seq + 1, args.anchor_tag, time.time_ns())
    checker.check(after, "sent batch")
    agent.send(json.dumps(after).encode())
    sent = time.monotonic()
    counted, answered = None, False
    for key, encoding, m in agent.messages(args.timeout_s):
        if m is None:
            raise SystemExit(f"{key}: a message that is not JSON")
        checker.check(m, key)
        if m["type"] in ("estimate", "status") and encoding != "application/json":
            raise SystemExit(f"{key}: encoding {encoding!r}, expected application/json")
        if m["type"] == "estimate" and m["stamp_ns"] == after["batch"]["stamp_ns"]:
            if not all(math.isfinite(v) for v in m["position_m"]):
                raise SystemExit(f"{key}: a non-finite position {m['position_m']}")
            answered = True
        if m["type"] == "status" and all(m["rejected"].get(r, 0) >= 1 for r in bad):
            counted = counted or time.monotonic() - sent
        if answered and counted is not None:
            break
    if counted is None or counted > 2.0:
        raise SystemExit(f"the bad messages were not all counted by reason within 2 s ({counted})")
    if not answered:
        raise SystemExit("the valid batch after the bad ones got no estimate")
    return counted


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", action="append", default=[], help="zenoh endpoint of the agent, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (for an agent that connects)")
    ap.add_argument("--site", required=True, help="the site's name (the topics' namespace)")
    ap.add_argument("--agent", type=int, required=True, help="the agent's id")
    ap.add_argument("--anchor-tag", type=int, required=True, help="an anchor tag of the site to hear")
    ap.add_argument("--batches", type=int, default=10, help="how many batches to send (without --check)")
    ap.add_argument("--timeout-s", type=float, default=20.0)
    ap.add_argument("--check", action="store_true", help="the contract test (needs jsonschema)")
    ap.add_argument("--schemas", type=pathlib.Path, default=SCHEMAS)
    args = ap.parse_args()
    if not args.connect and not args.listen:
        ap.error("give --connect (the agent listens) or --listen (the agent connects)")
    session = open_session(args.connect, args.listen)
    try:
        agent = Agent(session, args.site, args.agent)
        checker = Checker(args.schemas) if args.check else None
        seq, est = first_estimate(agent, args, checker, 0)
        print(f"estimate at {est['position_m']} m (90 % within {est['radius90_m']} m, frame {est['frame']})")
        if not args.check:
            for k in range(args.batches - 1):
                time.sleep(0.5)
                seq, est = first_estimate(agent, args, None, seq)
                print(f"estimate at {est['position_m']} m (90 % within {est['radius90_m']} m)")
            return
        counted = check_bad_input(agent, args, checker, seq)
        if not checker.seen.get("control"):
            # The agent's start-up Hellos can go out before this session's subscription is
            # matched (a loaded machine); an agent left without a batch asks for the next one
            # with a Hello every second, so wait for that.
            for key, _, m in agent.messages(5.0):
                if m is None:
                    raise SystemExit(f"{key}: a message that is not JSON")
                checker.check(m, key)
                if checker.seen.get("control"):
                    break
        print(f"bad input counted by reason after {counted:.2f} s; validated {checker.seen}")
        for kind in ("sensors", "estimate", "status", "control"):
            if not checker.seen.get(kind):
                raise SystemExit(f"no {kind} message was validated")
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
