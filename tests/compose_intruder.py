"""An intruder on the compose network (tests/test_compose_engine.py runs it in a container of
the skytow image): ``python compose_intruder.py ROUTER PART...`` with a valid
service's credentials in $SKYTOW_ZENOH_USER / $SKYTOW_ZENOH_PASSWORD.

It opens a valid session (retrying while the router starts), then tries a wrong password and
none, and until SIGTERM puts well-formed messages under other names on every part's keys: a
measurement signed as the sensor, a robot command signed as agent-2, a grant to the plant.
On SIGTERM it prints one JSON line: what the refused sessions did, and how many puts it made.
"""

import json
import os
import signal
import sys
import threading
import time

import msgpack
import zenoh

import skytow.plant  # noqa: F401  (installs the default system's wire layout, which the codec reads)
from skytow.transport import control
from skytow.transport.codec import make_message
from skytow.transport.session import make_config

SEQ = 10**6
PAUSE_S = 0.02
OPEN_RETRY_S = 60.0


def forged() -> dict[str, bytes]:
    command = {"robot": 2, "h": 3, "u": [0.5, 0.5, 0.5], "gain_per_s": 25.0, "hold_s": 0.01, "apply_at_s": 0.03}
    measurement = {"h": 3, "t_sample_s": 0.03, "q": [1.309, 1.309, 1.309, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]}

    def wire(kind: str, sender: str, body: dict) -> bytes:
        return msgpack.packb(make_message(kind, sender=sender, seq=SEQ, t_s=0.03, deliver_s=0.03, body=body).to_wire())

    return {"measurement": wire("measurement", "sensor", measurement),
            "command/robot/2": wire("command", "agent-2", command),
            "clock/grant/plant": msgpack.packb({"v": control.CONTROL_VERSION, "kind": "grant", "step": SEQ,
                                                 "t_s": 0.0, "work": {"plant": []}})}


def client(router: str, user, password) -> zenoh.Session:
    return zenoh.open(make_config("client", connect=[router], user=user, password=password))


def refused(router: str, user, password) -> str:
    try:
        client(router, user, password).close()
        return "connected"
    except zenoh.ZError:
        return "refused"


def main(router: str, *parts: str) -> int:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    user, password = os.environ["SKYTOW_ZENOH_USER"], os.environ["SKYTOW_ZENOH_PASSWORD"]
    deadline = time.monotonic() + OPEN_RETRY_S
    while True:
        try:
            valid = client(router, user, password)
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                print(json.dumps({"error": f"no session as {user} within {OPEN_RETRY_S:.0f} s"}), flush=True)
                return 1
            time.sleep(1.0)
    report = {"user": user, "wrong_password": refused(router, "sensor", "wrong"),
              "no_password": refused(router, None, None), "puts": 0}
    print("intruder: up", flush=True)
    publishers = [(valid.declare_publisher(f"skytow/{part}/{key}"), data) for part in parts
                  for key, data in forged().items()]
    while not stop.wait(PAUSE_S):
        for publisher, data in publishers:
            publisher.put(data)
            report["puts"] += 1
    valid.close()
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
