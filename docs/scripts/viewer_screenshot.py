"""The viewer screenshot in the docs: a Rerun recording served as a web viewer, captured by
headless Chromium (software WebGL) after the viewer has loaded.

    vmap-slam run --data.preset default --data.frames 40 --out /tmp/vdef --viewer.save /tmp/default.rrd
    python docs/scripts/viewer_screenshot.py /tmp/default.rrd docs/images/viewer_default.png

Needs ``chromium`` (Debian: ``apt-get install chromium``), ``websocket-client`` and the viewer
extra (``rerun``). The page is captured over Chrome's DevTools protocol after a real wait (the
web viewer compiles its WebAssembly and loads the recording first).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

WEB, GRPC, DEVTOOLS = 9091, 9877, 9223


def capture(url: str, out: Path, wait: float, size: tuple[int, int]) -> None:
    import websocket  # websocket-client

    browser = subprocess.Popen(
        ["chromium", "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", f"--window-size={size[0]},{size[1]}",
         f"--remote-debugging-port={DEVTOOLS}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        for _ in range(100):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{DEVTOOLS}/json"))
                break
            except OSError:
                time.sleep(0.2)
        page = next(t for t in tabs if t["type"] == "page")
        ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=120)
        calls = iter(range(1, 1000))

        def call(method: str, **params):
            n = next(calls)
            ws.send(json.dumps({"id": n, "method": method, "params": params}))
            while True:
                msg = json.loads(ws.recv())
                if msg.get("id") == n:
                    return msg

        call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1],
             deviceScaleFactor=1, mobile=False)  # fmt: skip
        call("Page.navigate", url=url)
        time.sleep(wait)
        shot = call("Page.captureScreenshot", format="png")
        out.write_bytes(base64.b64decode(shot["result"]["data"]))
    finally:
        os.killpg(browser.pid, signal.SIGKILL)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--wait", type=float, default=45.0, help="seconds before the capture")
    args = parser.parse_args()
    rerun = Path(sys.executable).with_name("rerun")
    server = subprocess.Popen(
        [str(rerun), "--serve-web", str(args.recording), "--web-viewer-port", str(WEB),
         "--port", str(GRPC)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        time.sleep(5)
        url = f"http://localhost:{WEB}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{GRPC}%2Fproxy"
        png = args.out.with_suffix(".full.png")
        capture(url, png, args.wait, (1600, 1000))
        from PIL import Image

        Image.open(png).convert("RGB").resize((1200, 750), Image.LANCZOS).save(
            args.out, optimize=True
        )
        png.unlink()
        print(f"wrote {args.out}")
    finally:  # the `rerun` script starts the viewer binary as a child: stop the whole group
        os.killpg(server.pid, signal.SIGKILL)


if __name__ == "__main__":
    main()
