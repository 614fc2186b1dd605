"""Simulated air-quality sensors on an MQTT broker (pm2_5, pm10, co2, temperature, humidity, voc).

Each sensor is its own MQTT connection and publishes, at ``--rate`` Hz:

* JSON on ``site/<site>/air/<id>/reading``::

      {"device": {"id": "air-1"}, "pm": {"pm2_5": 8.1, "pm10": 14.9}, "co2_ppm": 612,
       "temp_c": 21.4, "rh_pct": 44.0, "voc_ppb": 120, "ts": 1712345678.9}

* a legacy text line on ``legacy/air/<id>`` (for regex mapping)::

      id=air-1;pm25=8.1;pm10=14.9;co2=612;t=21.4;rh=44.0;voc=120

* ``online`` retained on ``site/<site>/air/<id>/status``; its last will is ``offline``.

It takes commands as JSON on ``site/<site>/air/<id>/cmd`` (``{"id": ..., "op":
"calibrate" | "set_rate", "rate": 1.0}``) and answers on ``.../cmd/reply`` with
``{"id": ..., "result": "ok" | "error", "message": ...}``; with ``--protocol 5``
it answers on the request's response topic with its correlation data instead.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import signal
import sys
import threading
import time
from typing import Any
from urllib.parse import urlsplit

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties


class Sensor:
    """One simulated sensor and its MQTT connection."""

    def __init__(self, args: argparse.Namespace, device_id: str, index: int):
        self.id = device_id
        self.args = args
        self.base = f"site/{args.site}/air/{device_id}"
        self.rate = args.rate
        self.offset = 0.0
        self.rng = random.Random(index)
        self.v5 = args.protocol == "5"
        self.connected = threading.Event()
        protocol = MQTTProtocolVersion.MQTTv5 if self.v5 else MQTTProtocolVersion.MQTTv311
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=f"air-{device_id}", protocol=protocol)
        self.client.will_set(f"{self.base}/status", "offline", qos=1, retain=True)
        self.client.on_connect = self.on_connect
        self.client.on_message = self.on_message
        self.client.reconnect_delay_set(0.2, 2.0)  # type: ignore[arg-type]  # floats work
        url = urlsplit(args.broker)
        self.client.connect_async(url.hostname or "127.0.0.1", url.port or 1883, keepalive=10)
        self.client.loop_start()

    def on_connect(self, client: mqtt.Client, userdata: Any, flags: Any, reason: Any, props: Any) -> None:
        if reason.is_failure:
            return
        client.subscribe(f"{self.base}/cmd", 1)
        client.publish(f"{self.base}/status", "online", qos=1, retain=True)
        self.connected.set()

    def on_message(self, client: mqtt.Client, userdata: Any, msg: mqtt.MQTTMessage) -> None:
        try:
            cmd = json.loads(msg.payload)
            op = cmd.get("op")
            if op == "calibrate":
                self.offset = 0.0
                result, message = "ok", "calibrated"
            elif op == "set_rate" and float(cmd.get("rate", 0)) > 0:
                self.rate = float(cmd["rate"])
                result, message = "ok", f"rate {self.rate:g} Hz"
            else:
                result, message = "error", f"unknown op {op!r}"
        except (ValueError, AttributeError, TypeError) as exc:
            cmd, result, message = {}, "error", f"bad command: {exc}"
        body = json.dumps(
            {"id": cmd.get("id") if isinstance(cmd, dict) else None, "result": result, "message": message}
        )
        props = msg.properties if self.v5 else None
        response_topic = getattr(props, "ResponseTopic", None)
        if response_topic:
            out = Properties(PacketTypes.PUBLISH)
            correlation = getattr(props, "CorrelationData", None)
            if correlation is not None:
                out.CorrelationData = correlation
            client.publish(response_topic, body, qos=1, properties=out)
        else:
            client.publish(f"{self.base}/cmd/reply", body, qos=1)

    def readings(self, t: float) -> dict[str, float]:
        wave = math.sin(t / 30.0 + self.rng.random())
        return {
            "pm2_5": round(8.0 + 3.0 * wave + self.rng.uniform(-0.5, 0.5), 2),
            "pm10": round(15.0 + 5.0 * wave + self.rng.uniform(-1, 1), 2),
            "co2": round(600 + 80 * wave + self.rng.uniform(-5, 5)),
            "temperature": round(21.0 + 0.8 * wave, 2),
            "humidity": round(45.0 - 4.0 * wave, 1),
            "voc": round(120 + 30 * wave),
        }

    def publish(self, t: float) -> None:
        r = self.readings(t)
        doc = {
            "device": {"id": self.id},
            "pm": {"pm2_5": r["pm2_5"], "pm10": r["pm10"]},
            "co2_ppm": r["co2"],
            "temp_c": r["temperature"],
            "rh_pct": r["humidity"],
            "voc_ppb": r["voc"],
            "ts": time.time(),
        }
        self.client.publish(f"{self.base}/reading", json.dumps(doc), qos=1)
        line = (
            f"id={self.id};pm25={r['pm2_5']};pm10={r['pm10']};co2={r['co2']};t={r['temperature']};"
            f"rh={r['humidity']};voc={r['voc']}"
        )
        self.client.publish(f"legacy/air/{self.id}", line, qos=1)

    def shutdown(self) -> None:
        self.client.publish(f"{self.base}/status", "offline", qos=1, retain=True).wait_for_publish(2.0)
        self.client.disconnect()
        self.client.loop_stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--broker", default="mqtt://127.0.0.1:1883", help="broker URL")
    parser.add_argument("--count", type=int, default=1, help="sensors in this process")
    parser.add_argument("--prefix", default="air-", help="sensor ids are <prefix><n>")
    parser.add_argument("--site", default="wh1", help="site topic level")
    parser.add_argument("--rate", type=float, default=1.0, help="readings per second")
    parser.add_argument("--protocol", choices=["3.1.1", "5"], default="3.1.1")
    args = parser.parse_args()

    sensors = [Sensor(args, f"{args.prefix}{i + 1}", i) for i in range(args.count)]
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    for s in sensors:
        s.connected.wait(10)
    print(f"{len(sensors)} air sensors up on {args.broker}", flush=True)
    start = time.monotonic()
    due = {s.id: start for s in sensors}
    while not stop.is_set():
        now = time.monotonic()
        for s in sensors:
            if now >= due[s.id] and s.connected.is_set():
                s.publish(now - start)
                due[s.id] = now + 1.0 / s.rate
        stop.wait(0.02)
    for s in sensors:
        s.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
