"""Open a GLB in a real viewer: three.js's GLTFLoader in headless Chromium, from the tests.

``render_glb(glb_bytes)`` serves ``index.html`` (beside this file), three.js's module files
(``node_modules/three``, pinned in package.json) and the GLB from an HTTP server bound to
127.0.0.1 on a free port, starts Debian's ``chromium`` headless with a fresh profile on
that page and waits for the page to POST its result: ``ok`` (the GLTFLoader loaded it),
per-mesh facts (material type, whether it has UVs and a texture map of which size), the
scene's node names, the console warnings and errors, and the canvas -- the object rendered
once from the glTF front (+Z) on a black background -- as a PNG. Nothing is fetched from
outside; Chromium's background networking is off.

``viewer_missing()`` says why it cannot run (no ``chromium``, no ``node_modules/three``:
run ``npm ci``), or ``None``.

Also a command: ``python tests/viewer/viewer.py FILE.glb SHOT.png`` renders a file and
prints what the page reported.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
THREE = ROOT / "node_modules" / "three"

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
    "--no-default-browser-check", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
]


def chromium_path() -> str | None:
    """The Chromium executable (``$CMR_CHROMIUM``, else ``chromium`` on PATH), or ``None``."""
    env = os.environ.get("CMR_CHROMIUM")
    if env:
        return env if shutil.which(env) else None
    for name in ("chromium", "chromium-browser"):
        p = shutil.which(name)
        if p:
            return p
    return None


def viewer_missing() -> str | None:
    """``None`` when the viewer check can run, else the reason it cannot."""
    if chromium_path() is None:
        return "chromium is not installed (apt-get install chromium)"
    if not (THREE / "examples" / "jsm" / "loaders" / "GLTFLoader.js").is_file():
        return "npm package three is not installed (run `npm ci` at the repo root)"
    return None


@dataclass
class ViewerResult:
    """What the page reported.

    Attributes:
        ok: the GLTFLoader loaded the file (textures that fail to decode do not make it fail:
            three.js then logs a warning and leaves the material without a map).
        error: why not, when ``ok`` is false.
        meshes: one dict per mesh: ``mesh``, ``material``, ``vertices``, ``hasUV``, ``map``
            (``{"width", "height", "colorSpace"}`` or ``None``).
        nodes: names of the scene's nodes.
        logs: console warnings and errors (``"warn: ..."``, ``"error: ..."``).
        image: ``(H, W, 3)`` uint8 RGB screenshot of the canvas, or ``None``.
        seconds: wall time from starting Chromium to the report.
    """

    ok: bool
    error: str | None = None
    meshes: list = field(default_factory=list)
    nodes: list = field(default_factory=list)
    logs: list = field(default_factory=list)
    image: np.ndarray | None = None
    seconds: float = 0.0
    revision: str | None = None

    def textured_meshes(self) -> list:
        return [m for m in self.meshes if m.get("map")]


def _handler(files: dict, results: list, done: threading.Event):
    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *a):  # quiet
            pass

        def _send(self, code: int, body: bytes, ctype: str = "text/plain"):
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):  # noqa: N802
            path = self.path.split("?", 1)[0]
            if path in files:
                body, ctype = files[path]
                return self._send(200, body, ctype)
            if path.startswith("/three/"):
                rel = Path(path[len("/three/"):])
                target = (THREE / rel).resolve()
                if THREE.resolve() in target.parents and target.is_file() and target.suffix == ".js":
                    return self._send(200, target.read_bytes(), "text/javascript")
            self._send(404, b"not found")

        def do_POST(self):  # noqa: N802
            if self.path != "/result":
                return self._send(404, b"not found")
            n = int(self.headers.get("Content-Length", "0"))
            results.append(self.rfile.read(n))
            self._send(200, b"ok")
            done.set()

    return Handler


def render_glb(glb: bytes, size: int = 256, timeout: float = 60.0) -> ViewerResult:
    """Load ``glb`` (the file's bytes) in three.js in headless Chromium; see the module doc.

    Raises ``RuntimeError`` when the viewer cannot run or the page does not report within
    ``timeout`` seconds (with Chromium's stderr tail).
    """
    why = viewer_missing()
    if why:
        raise RuntimeError(why)
    files = {"/": ((HERE / "index.html").read_bytes(), "text/html"),
             "/index.html": ((HERE / "index.html").read_bytes(), "text/html"),
             "/model.glb": (bytes(glb), "model/gltf-binary"),
             "/favicon.ico": (b"", "image/x-icon")}
    results: list[bytes] = []
    done = threading.Event()
    server = ThreadingHTTPServer(("127.0.0.1", 0), _handler(files, results, done))
    port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cmr-chromium-") as profile:
        cmd = [chromium_path(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={size},{size}",
               f"http://127.0.0.1:{port}/index.html?size={size}"]
        log = Path(profile) / "stderr.txt"
        with open(log, "wb") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
            try:
                deadline = time.monotonic() + timeout
                got = False
                while not got and time.monotonic() < deadline and proc.poll() is None:
                    got = done.wait(0.1)
                got = got or done.wait(0.5)  # a report that raced the browser's exit
            finally:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(10)
                server.shutdown()
                server.server_close()
        stderr = log.read_text(errors="replace")
    seconds = time.perf_counter() - t0
    if not got:
        tail = "\n".join(stderr.strip().splitlines()[-15:])
        why = (f"chromium exited ({proc.returncode}) before the page reported" if seconds < timeout
               else f"the viewer page did not report within {timeout:.0f} s")
        raise RuntimeError(f"{why}; chromium said:\n{tail}")
    d = json.loads(results[0])
    image = None
    if d.get("png"):
        from PIL import Image

        raw = base64.b64decode(d["png"].split(",", 1)[1])
        image = np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"))
    return ViewerResult(ok=bool(d.get("ok")), error=d.get("error"), meshes=d.get("meshes", []),
                        nodes=d.get("nodes", []), logs=d.get("logs", []), image=image, seconds=seconds,
                        revision=d.get("three"))


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python tests/viewer/viewer.py FILE.glb SHOT.png")
    res = render_glb(Path(sys.argv[1]).read_bytes())
    if res.image is not None:
        from PIL import Image

        Image.fromarray(res.image).save(sys.argv[2])
    print(json.dumps({k: v for k, v in res.__dict__.items() if k != "image"}, indent=2))
    sys.exit(0 if res.ok else 1)
