"""Picture of a recording as rerun's web viewer opens it: a PNG from headless Chromium.
Shows what a user sees first (the blueprint's tabs, the 3D camera, the plots).

    python tools/render_viewer.py run.rrd --out docs/viewer.png

Serves rerun-sdk's own web viewer and the ``.rrd`` on 127.0.0.1 (no network needed),
opens the viewer on the file in Chromium (software WebGL), waits until the picture stops
changing, and writes the screenshot. Needs Chromium and Playwright for Python, which are
not warpfinger dependencies: ``apt-get install chromium`` and ``pip install playwright``
(Playwright drives the system Chromium; no browser download).
"""

from __future__ import annotations

import argparse
import hashlib
import http.server
import shutil
import sys
import tempfile
import threading
import time
from functools import partial
from pathlib import Path
from urllib.parse import quote

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync",
                  # WebGL without a GPU: ANGLE on SwiftShader.
                  "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


class _FileHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with CORS, so the viewer (another port) may fetch the recording."""

    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def serve_file(path: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    """Serve ``path``'s folder on a free port; return the server and the file's URL."""
    handler = partial(_FileHandler, directory=str(path.parent))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/{quote(path.name)}"


def serve_viewer(port: int) -> str:
    """rerun-sdk's web viewer on ``port`` (in this process); return its base URL."""
    import rerun as rr

    rr.serve_web_viewer(web_port=port, open_browser=False)
    return f"http://127.0.0.1:{port}/"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def screenshot(url: str, out: Path, *, width: int, height: int, chromium: str,
               min_wait_s: float, max_wait_s: float) -> int:
    """Open ``url`` and write a PNG once two screenshots 2 s apart agree; return its size."""
    from playwright.sync_api import sync_playwright

    profile = tempfile.mkdtemp(prefix="render_viewer_")
    try:
        with sync_playwright() as pw:
            context = pw.chromium.launch_persistent_context(
                profile, executable_path=chromium, headless=True, args=CHROMIUM_FLAGS,
                viewport={"width": width, "height": height}, device_scale_factor=1)
            page = context.new_page()
            page.goto(url)
            page.wait_for_selector("canvas", timeout=max_wait_s * 1e3)
            started, last, png = time.monotonic(), None, b""
            while time.monotonic() - started < max_wait_s:
                time.sleep(2.0)
                png = page.screenshot()
                digest = hashlib.sha256(png).hexdigest()
                if digest == last and time.monotonic() - started >= min_wait_s:
                    break
                last = digest
            context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    return len(png)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("rrd", type=Path, help="the recording (.rrd)")
    p.add_argument("--out", type=Path, default=Path("viewer.png"), help="PNG to write")
    p.add_argument("--width", type=int, default=1280, help="window width [px]")
    p.add_argument("--height", type=int, default=720, help="window height [px]")
    p.add_argument("--chromium", default="/usr/bin/chromium", help="Chromium executable")
    p.add_argument("--min-wait-s", type=float, default=15.0,
                   help="wait at least this long for the viewer to load and draw [s]")
    p.add_argument("--max-wait-s", type=float, default=120.0, help="give up after [s]")
    args = p.parse_args(argv)
    if not args.rrd.is_file():
        p.error(f"{args.rrd}: no such recording")
    if not Path(args.chromium).is_file():
        p.error(f"--chromium {args.chromium}: not found (apt-get install chromium)")
    server, file_url = serve_file(args.rrd.resolve())
    try:
        viewer = serve_viewer(_free_port())
        url = f"{viewer}?url={quote(file_url, safe='')}&renderer=webgl"
        size = screenshot(url, args.out, width=args.width, height=args.height,
                          chromium=args.chromium, min_wait_s=args.min_wait_s,
                          max_wait_s=args.max_wait_s)
    finally:
        server.shutdown()
    print(f"wrote {args.out} ({size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
