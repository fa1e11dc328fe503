"""Screenshot a page in headless Chromium once it has drawn (Chrome DevTools Protocol).

`chromium --screenshot` shoots at the load event, long before a WebAssembly app such as rerun's web
viewer has drawn anything; this drives the browser over its DevTools websocket instead, and shoots
again every few seconds until the picture shows what is wanted (`until`) or the deadline passes:
    python tests/support/cdp_screenshot.py URL OUT.png [--wait 20] [--size 1600x1000]
Prints what the page said in its console. Exit code 0 when the PNG was written.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

Until = Callable[[bytes], bool]
"""Says whether a screenshot (PNG bytes) shows what is wanted."""


async def _shoot(ws_url: str, url: str, out: Path, wait_s: float, width: int, height: int,
                 until: Until | None, timeout_s: float, every_s: float) -> list[str]:
    import websockets

    console: list[str] = []
    # no keepalive pings: a browser busy compiling and drawing on a loaded CPU answers them late, and
    # the connection is local; the deadline below bounds every wait instead
    async with websockets.connect(ws_url, max_size=64 * 2**20, ping_interval=None) as ws:
        ids = iter(range(1, 10_000))

        async def call(method: str, **params: object) -> dict:
            mid = next(ids)
            await ws.send(json.dumps({"id": mid, "method": method, "params": params}))
            while True:
                msg = json.loads(await ws.recv())
                if msg.get("method") in ("Runtime.consoleAPICalled", "Runtime.exceptionThrown"):
                    console.append(json.dumps(msg.get("params"))[:300])
                if msg.get("id") == mid:
                    return msg.get("result", {})

        await call("Runtime.enable")
        await call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        await call("Page.navigate", url=url)
        start = time.monotonic()

        async def read_events(until_t: float) -> None:  # keep reading events while the app loads and draws
            while time.monotonic() < until_t:
                try:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=max(0.05, until_t - time.monotonic())))
                except asyncio.TimeoutError:
                    return
                if msg.get("method") in ("Runtime.consoleAPICalled", "Runtime.exceptionThrown"):
                    console.append(json.dumps(msg.get("params"))[:300])

        await read_events(start + wait_s)
        while True:
            left = timeout_s - (time.monotonic() - start)
            try:  # a busy renderer takes its time to hand over a frame
                shot = await asyncio.wait_for(call("Page.captureScreenshot", format="png"), timeout=max(left, 10.0))
            except asyncio.TimeoutError:
                if not out.exists():
                    raise TimeoutError(f"no screenshot within {timeout_s:.0f} s") from None
                break  # the last shot is kept
            png = base64.b64decode(shot["data"])
            out.write_bytes(png)
            if until is None or until(png) or time.monotonic() - start > timeout_s:
                break
            await read_events(time.monotonic() + every_s)
    return console


def chromium_path() -> str | None:
    """The Chromium executable (Debian package `chromium`), or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def screenshot(url: str, out: Path, wait_s: float = 20.0, size: tuple[int, int] = (1600, 1000), chromium: str | None = None,
               until: Until | None = None, timeout_s: float = 120.0, every_s: float = 3.0) -> list[str]:
    """Open `url` in headless Chromium, wait `wait_s`, save a PNG to `out`; with `until`, shoot again
    every `every_s` until `until(png)` holds or `timeout_s` has passed (the last shot is kept: the
    caller checks it). Returns the page's console lines."""
    exe = chromium or chromium_path()
    if exe is None:
        raise FileNotFoundError("chromium is not installed (Debian package `chromium`)")
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as profile:  # a dying browser still writes there
        proc = subprocess.Popen([exe, "--headless=new", "--no-sandbox", "--no-first-run", "--remote-debugging-port=0",
                                 f"--user-data-dir={profile}", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                 f"--window-size={size[0]},{size[1]}", "about:blank"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port_file = Path(profile) / "DevToolsActivePort"
            deadline = time.monotonic() + 120  # a loaded box takes its time
            while not port_file.exists() or len(port_file.read_text().splitlines()) < 2:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("chromium did not open its DevTools port")
                time.sleep(0.1)
            port = int(port_file.read_text().splitlines()[0])
            import urllib.request

            targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
            page = next(t for t in targets if t.get("type") == "page")
            return asyncio.run(_shoot(page["webSocketDebuggerUrl"], url, out, wait_s, *size, until, timeout_s, every_s))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("out", type=Path)
    ap.add_argument("--wait", type=float, default=20.0)
    ap.add_argument("--size", default="1600x1000")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    lines = screenshot(a.url, a.out, a.wait, (w, h))
    print("\n".join(lines[-20:]))
