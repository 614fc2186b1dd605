"""A platform on the fleetmesh bus, in plain Python with the Zenoh binding only (no fleetmesh import).

It gets every robot's latest state with one get, follows state changes and
presence live, and sends one command, printing the reply:

    python examples/platform_consumer.py --connect tcp/127.0.0.1:7447 \
        --command mir/mir-1 --action '{"type": "move_to_goal", "goal": "A"}'

With platforms configured on the gateway, pass ``--platform ID`` and put the
platform's secret in the environment variable named by ``--token-env``.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
import uuid
from typing import Any

import zenoh


def open_session(endpoint: str) -> zenoh.Session:
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def latest_states(session: zenoh.Session) -> dict[str, dict]:
    """One get on the gateways' last-value caches: every robot's latest state."""
    out = {}
    for reply in session.get("fleetmesh/robot/**/state", timeout=3.0):
        if reply.ok is not None:
            out[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_bytes())
    return out


def send(session: zenoh.Session, robot: str, action: dict, platform: str | None, token: str | None) -> dict:
    """Send one Command and return its CommandReply (or an 'unreachable' of our own when nobody answers)."""
    fleet, robot_id = robot.split("/", 1)
    command = {"id": uuid.uuid4().hex[:12], "robot_id": robot_id, "fleet": fleet, "action": action}
    kwargs: dict[str, Any] = {"payload": json.dumps(command), "timeout": 30.0}
    if platform:
        kwargs["attachment"] = json.dumps({"platform": platform, "token": token})
    for reply in session.get(f"fleetmesh/robot/{fleet}/{robot_id}/cmd", **kwargs):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        return {"status": "failed", "message": reply.err.payload.to_string()}
    return {"status": "unreachable", "message": "no gateway answered"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="a gateway or router endpoint")
    p.add_argument("--follow", type=float, default=5.0, help="seconds to follow live updates")
    p.add_argument("--command", metavar="FLEET/ROBOT", help="robot to send --action to")
    p.add_argument("--action", default='{"type": "pause"}', help="the action, as JSON")
    p.add_argument("--platform", help="platform id, when the gateway has platforms configured")
    p.add_argument("--token-env", help="environment variable holding the platform's secret")
    args = p.parse_args()

    session = open_session(args.connect)
    try:
        states = latest_states(session)
        print(f"{len(states)} robots:")
        for key, s in sorted(states.items()):
            pose = s.get("pose") or {}
            print(
                f"  {key}: {s['operational_state']} at ({pose.get('x', 0):.2f}, {pose.get('y', 0):.2f}) "
                f"battery {((s.get('battery') or {}).get('percent'))}"
            )

        counts = {"states": 0}
        lock = threading.Lock()

        def on_state(sample: zenoh.Sample) -> None:  # runs on a Zenoh thread
            with lock:
                counts["states"] += 1

        def on_presence(sample: zenoh.Sample) -> None:
            alive = "appeared" if sample.kind == zenoh.SampleKind.PUT else "vanished"
            print(f"  presence: {sample.key_expr} {alive}")

        sub = session.declare_subscriber("fleetmesh/robot/*/*/state", on_state)
        live = session.liveliness().declare_subscriber("fleetmesh/robot/*/*", on_presence, history=False)
        if args.command:
            token = os.environ.get(args.token_env) if args.token_env else None
            reply = send(session, args.command, json.loads(args.action), args.platform, token)
            print(f"reply from {args.command}: {reply['status']}: {reply.get('message', '')}")
        time.sleep(args.follow)
        print(f"{counts['states']} state updates in {args.follow:.0f} s")
        sub.undeclare()
        live.undeclare()
    finally:
        session.close()


if __name__ == "__main__":
    main()
