"""Does the Foxglove live view change the loop's timing?  ``python -m benchmarks.live_lateness``

Starts ``rpmctl serve`` (the 250 Hz service test profile, real time, the simulator in the
daemon's process) twice: without the live view, and with it and a WebSocket client
subscribed to every topic; each time it enables, runs the paper's line ``--repeats`` times
and reads the loop's lateness p99 and missed cycles from ``status``.  Prints both and the
ratio.  Timing on a shared machine varies: alternate runs (``--rounds``) and compare.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.procs import end  # noqa: E402
from benchmarks.sync_gaps import _free_port  # noqa: E402
from rpmctl.client import DaemonClient, ask, wait_ready  # noqa: E402


def _ask(sock, req, timeout=60):
    return ask(sock, req, timeout)


def _subscriber(url: str, stop: threading.Event, counts: dict) -> None:
    from websockets.sync.client import connect

    with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=10) as ws:
        subscribed = set()
        while not stop.is_set():
            try:
                m = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "advertise":
                    subs = [{"id": ch["id"], "channelId": ch["id"]} for ch in d["channels"] if ch["id"] not in subscribed]
                    subscribed |= {s["id"] for s in subs}
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            else:
                counts["messages"] = counts.get("messages", 0) + 1


def one_run(live: bool, repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sock = str(tmp / "control.sock")
        port = _free_port()
        cfg = tmp / "svc.yaml"
        cfg.write_text(yaml.safe_dump({"profile": str(ROOT / "tests/data/profile-service.yaml"), "socket": sock,
                                       "log_dir": str(tmp), "live": live, "live_port": port}))
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        p = subprocess.Popen([sys.executable, "-m", "rpmctl.cli", "serve", "--config", str(cfg)], cwd=ROOT, env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        stop, counts = threading.Event(), {}
        sub = None
        try:
            deadline = time.monotonic() + 30
            while not os.path.exists(sock) and time.monotonic() < deadline:
                time.sleep(0.1)
            wait_ready(sock, 30)
            if live:
                sub = threading.Thread(target=_subscriber, args=(f"ws://127.0.0.1:{port}", stop, counts), daemon=True)
                sub.start()
            _ask(sock, {"cmd": "enable"})
            line = yaml.safe_load(open(ROOT / "profiles/trajectories/line.yaml"))
            line["repeats"] = repeats
            s0 = _ask(sock, {"cmd": "status"})
            with DaemonClient(sock, timeout=600) as c:
                c.send({"cmd": "track", "name": "line", "trajectory": yaml.safe_dump(line)})
                for r in c.replies():
                    if r.get("event") in ("done", "rejected") or r.get("ok") is False:
                        final = r
                        break
            s1 = _ask(sock, {"cmd": "status"})
            _ask(sock, {"cmd": "disable"})
            return {"live": live, "outcome": final.get("outcome"), "lateness_p99_us": s1["loop"]["lateness_p99_us"],
                    "missed": s1["missed_cycles"] - s0["missed_cycles"], "cycles": s1["cycles"] - s0["cycles"],
                    "live_messages": counts.get("messages", 0)}
        finally:
            stop.set()
            end(p, 15)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    rows = []
    for _ in range(a.rounds):
        for live in (False, True):
            r = one_run(live, a.repeats)
            rows.append(r)
            print(json.dumps(r), flush=True)
    off = [r["lateness_p99_us"] for r in rows if not r["live"] and r["lateness_p99_us"] is not None]
    on = [r["lateness_p99_us"] for r in rows if r["live"] and r["lateness_p99_us"] is not None]
    if off and on:
        print(f"lateness p99 (last 1000 cycles of each job): live off {min(off):.0f}-{max(off):.0f} us, "
              f"live on with a subscriber {min(on):.0f}-{max(on):.0f} us; ratio of medians "
              f"{sorted(on)[len(on) // 2] / sorted(off)[len(off) // 2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
