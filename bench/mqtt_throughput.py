"""MQTT out: what ``publish`` costs the detection path, and how fast a local broker takes events.

Starts a mosquitto of its own on a free port (Debian's package), then: the cost of one
``publish`` call with nobody sending (the queue full, the oldest dropped: the worst case on the
detection path), and the time until ``n`` position events are all acknowledged at QoS 1.
Run: .venv/bin/python bench/mqtt_throughput.py [N]
"""

from __future__ import annotations

import getpass
import io
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from canspoofd.log import configure
from canspoofd.model.events import Position
from canspoofd.sinks.mqtt import MqttConfig, MqttPublisher, MqttThread, parse_mqtt_url


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def main(n: int) -> None:
    binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    event = Position(time=1.0, lat=48.1, lon=11.5, speed_mps=10.0, course_deg=90.0)
    configure(json=True, stream=io.StringIO())  # the publisher's log lines are not the figures
    dead = MqttPublisher(MqttConfig(parse_mqtt_url("mqtt://127.0.0.1:1"), "bench"))
    calls = 100_000
    start = time.perf_counter()
    for _ in range(calls):
        dead.publish(event)
    per_call_us = (time.perf_counter() - start) / calls * 1e6
    print(f"publish(), nobody sending: {per_call_us:.1f} us per event ({dead.dropped} dropped)")
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        conf = Path(tmp) / "mosquitto.conf"
        conf.write_text(
            f"listener {port} 127.0.0.1\nallow_anonymous true\nuser {getpass.getuser()}\n"
        )
        broker = subprocess.Popen(
            [binary, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            for _ in range(3):
                publisher = MqttPublisher(
                    MqttConfig(parse_mqtt_url(f"mqtt://127.0.0.1:{port}"), "b")
                )
                thread = MqttThread(publisher)
                thread.start()
                deadline = time.monotonic() + 10
                while not publisher.connected and time.monotonic() < deadline:
                    time.sleep(0.01)
                start = time.perf_counter()
                for _ in range(n):
                    thread.publish(event)
                assert thread.close(120), "not all acknowledged"
                elapsed = time.perf_counter() - start
                print(f"{n} events acknowledged in {elapsed:.2f} s: {n / elapsed:.0f} events/s")
        finally:
            broker.terminate()
            broker.wait(10)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000)
