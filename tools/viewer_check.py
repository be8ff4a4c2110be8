"""`make viewer-check`: open recordings in the real Rerun web viewer (headless Chromium, software rendering),
take a screenshot of every tab and fail when a view shows nothing.

For each recording: `rerun --serve-web` serves it on 127.0.0.1; Chromium (driven through the DevTools
protocol over a pipe, so no port and no websocket library) loads the web viewer; then, per tab, a
blueprint that opens that tab (the recording's own layout, `active_tab`) is sent to the viewer through
the same server, and the page is captured to `OUT/<recording>_<n>_<tab>.png`.

"Empty" is decided against a blank reference: the same layout whose views match no entity, captured in
the same session. A view counts as empty when, inside its rectangle, fewer than `--min-changed` of the
pixels differ from the blank capture. The rectangles follow from the layout's shares, measured inside
the viewport that the blank capture shows.

Usage: python tools/viewer_check.py [RRD ...] [--out out/viewer] [--wait 45]
Without RRD files it annotates one BigANT and one Multipod test recording of `recordings/` with models
fitted in quick mode (`agbr demo --quick --out out/viewer-demo`, reused when present).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 1280, 800


# --- Chromium through the DevTools protocol on a pipe (fd 3 in, fd 4 out, NUL-separated JSON) ------------


class Browser:
    """Headless Chromium with `--remote-debugging-pipe`; `call(method, **params)` on the page target."""

    def __init__(self, chromium: str, user_dir: Path):
        r_in, w_in = os.pipe()  # we write → chromium reads on fd 3
        r_out, w_out = os.pipe()  # chromium writes on fd 4 → we read
        args = [
            chromium,
            "--headless=new",
            "--no-sandbox",
            "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader",
            "--remote-debugging-pipe",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            f"--window-size={WIDTH},{HEIGHT}",
            f"--user-data-dir={user_dir}",
            "about:blank",
        ]

        def fds():
            os.dup2(r_in, 3)
            os.dup2(w_out, 4)

        # the pipe ends must sit on fds 3 and 4 in the child; this script runs no threads, so preexec is safe
        self.proc = subprocess.Popen(
            args,
            pass_fds=(3, 4),
            preexec_fn=fds,  # noqa: PLW1509 stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        os.close(r_in)
        os.close(w_out)
        self._w, self._r = os.fdopen(w_in, "wb", buffering=0), os.fdopen(r_out, "rb", buffering=0)
        self._buf, self._id, self.session = b"", 0, None
        self.console: list[str] = []  # the page's console messages and exceptions
        targets = self._call(None, "Target.getTargets")["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self.session = self._call(None, "Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        self.call("Page.enable")
        self.call("Runtime.enable")
        self.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False)

    def _send(self, msg: dict) -> None:
        self._w.write(json.dumps(msg).encode() + b"\0")

    def _recv(self) -> dict:
        while b"\0" not in self._buf:
            chunk = self._r.read(1 << 16)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def _call(self, session, method: str, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        self._send(msg)
        while True:
            reply = self._recv()
            method_ = reply.get("method")
            if method_ == "Runtime.consoleAPICalled":
                self.console.append(
                    " ".join(str(a.get("value", a.get("description", ""))) for a in reply["params"]["args"])
                )
            elif method_ == "Runtime.exceptionThrown":
                self.console.append("exception: " + json.dumps(reply["params"]["exceptionDetails"])[:2000])
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def call(self, method: str, **params):
        return self._call(self.session, method, **params)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        try:
            self._call(None, "Browser.close")
        except (RuntimeError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.3)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout:.0f} s")


class Server:
    """`rerun --serve-web FILE` on 127.0.0.1 in its own process group (the Python wrapper's child holds
    the ports, so the whole group is stopped)."""

    def __init__(self, rrd: Path, log: Path):
        self.web, self.grpc = free_port(), free_port()
        rerun = Path(sys.executable).with_name("rerun")
        with open(log, "wb") as fh:
            self.proc = subprocess.Popen(
                [
                    str(rerun),
                    "--serve-web",
                    "--bind",
                    "127.0.0.1",
                    "--web-viewer-port",
                    str(self.web),
                    "--port",
                    str(self.grpc),
                    str(rrd),
                ],
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        wait_port(self.web)
        wait_port(self.grpc)

    @property
    def proxy(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc}/proxy"

    @property
    def page(self) -> str:
        from urllib.parse import quote

        return f"http://127.0.0.1:{self.web}/?url={quote(self.proxy, safe='')}"

    def stop(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def send_blueprint(proxy: str, application_id: str, recording_id: str, bp) -> None:
    """Make `bp` the active layout of the viewer connected to `proxy` (same application and recording)."""
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=False)
    rec.connect_grpc(proxy, default_blueprint=None)
    rec.send_blueprint(bp, make_active=True, make_default=False)
    rec.flush()
    rec.disconnect()


# --- the recordings, the layout's rectangles, and the check -----------------------------------------------


@dataclass
class Case:
    """One recording to check: its file, the annotation behind it and its title."""

    title: str
    rrd: Path
    ann: object


def prepare(recordings: Path, demo_dir: Path, out: Path, say) -> list[Case]:
    """One BigANT and one Multipod test recording, annotated with the quick-mode models of
    `agbr demo --quick` (run into `demo_dir` unless its models are there)."""
    import agbr_rerun as ar
    from agbr_rerun.experiments import load_manifest

    entries = load_manifest(recordings)
    models_dir = demo_dir / "models"
    if not any(models_dir.glob("*_agbr.npz")):
        from agbr_rerun.demo import run_demo

        say(f"fitting quick models: agbr demo --quick --out {demo_dir}")
        run_demo(recordings, demo_dir, quick=True, convert=False, say=say)
    cases = []
    for exp in ("bigant", "multipod"):
        entry = next(e for e in entries if e["experiment"] == exp and e["split"] == "test")
        trial = ar.read_trial(recordings / entry["file"])
        if entry.get("bodies_file"):
            trial.bodies = ar.read_trial(recordings / entry["bodies_file"]).bodies
        models = {
            m: ar.load_model(p)
            for m in ("phase", "geometric", "gbr", "agbr")
            if (p := models_dir / f"{exp}_{m}.npz").is_file()
        }
        ann = ar.annotate(trial, models)
        rrd = ann.save_rrd(out / f"{exp}.rrd")
        say(f"wrote {rrd} ({Path(entry['file']).name}, models {', '.join(models)})")
        cases.append(Case(exp, rrd, ann))
    return cases


def view_boxes(tab: str, weight_models: list[str]) -> dict[str, tuple[float, float, float, float]]:
    """Rectangles (x0, y0, x1, y1, as fractions of the viewport) of every view shown with `tab` open, from
    the layout's shares (docs/viewer.md): left column 3D 5 : paths 5 : legend 1; right column the tab."""
    boxes = {}
    left = [("3D (current stride)", 5), ("paths (all strides, from above)", 5), ("legend", 1)]
    y = 0.0
    for name, share in left:
        h = share / 11
        boxes[name] = (0.0, y, 0.5, y + h)
        y += h
    tab_bar = 0.03
    if tab in ("velocity", "residuals", "strides"):
        coords = ("vx", "vy", "omega") if tab == "velocity" else ("x", "y", "theta")
        h = (1 - tab_bar) / 3
        for i, c in enumerate(coords):
            boxes[f"{tab} {c}"] = (0.5, tab_bar + i * h, 1.0, tab_bar + (i + 1) * h)
    elif tab == "summary":
        boxes["summary"] = (0.5, tab_bar, 1.0, 1.0)
    else:  # a branches tab: weights 3 : stride means 2 : (dominant | entropy) 2
        u = (1 - tab_bar) / 7
        boxes[f"{tab}: weights"] = (0.5, tab_bar, 1.0, tab_bar + 3 * u)
        boxes[f"{tab}: stride means"] = (0.5, tab_bar + 3 * u, 1.0, tab_bar + 5 * u)
        boxes[f"{tab}: dominant"] = (0.5, tab_bar + 5 * u, 0.75, 1.0)
        boxes[f"{tab}: entropy"] = (0.75, tab_bar + 5 * u, 1.0, 1.0)
    return boxes


def decode(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def viewport(blank: np.ndarray) -> tuple[int, int]:
    """(top, bottom) pixel rows of the viewport: below the top bar and above the time panel, found as the
    outermost rows of the blank capture that differ from the row just above them (panel borders)."""
    H = blank.shape[0]
    edge = np.abs(np.diff(blank, axis=0)).max(axis=2).mean(axis=1) > 20  # a full-width border line
    rows = np.flatnonzero(edge)
    top = next((r + 1 for r in rows if r < 0.15 * H), int(0.05 * H))
    bottom = next((r for r in rows[::-1] if r > 0.8 * H), int(0.92 * H))
    return top, bottom


def changed_fraction(img: np.ndarray, blank: np.ndarray, box, top: int, bottom: int, margin: float = 0.12) -> float:
    """Fraction of the pixels inside `box` (shrunk by `margin` of its size on every side, which leaves out
    title bars and borders) that differ from the blank capture."""
    W = img.shape[1]
    x0, y0, x1, y1 = box
    hh = bottom - top
    X0, X1 = int(W * (x0 + margin * (x1 - x0))), int(W * (x1 - margin * (x1 - x0)))
    Y0, Y1 = int(top + hh * (y0 + margin * (y1 - y0))), int(top + hh * (y1 - margin * (y1 - y0)))
    a, b = img[Y0:Y1, X0:X1], blank[Y0:Y1, X0:X1]
    return float((np.abs(a - b).max(axis=2) > 24).mean()) if a.size else 0.0


def recording_drawn(img: np.ndarray) -> bool:
    """Whether the middle of the left column (3D views; below the top bar and its orange software-rendering
    notice, right of where the sources panel of the welcome screen has its blue selection, above the time
    panel) shows coloured pixels, whose channels spread by more than 80: markers, paths. The UI itself is
    grey, so until the recording's data arrive there are none."""
    H, W = img.shape[:2]
    box = img[int(0.08 * H) : int(0.6 * H), int(0.2 * W) : W // 2]
    return bool(((box.max(axis=2) - box.min(axis=2)) > 80).mean() > 0.001)


def settle(browser: Browser, timeout: float, *, interval: float = 3.0) -> np.ndarray | None:
    """Capture until two captures in a row agree (< 0.2 % of the pixels differ); the last capture (None on
    timeout). Its PNG bytes are left in `settle.png`."""
    t0, prev = time.monotonic(), None
    while time.monotonic() - t0 < timeout:
        time.sleep(interval)
        png = browser.screenshot()
        img = decode(png)
        if prev is not None and (np.abs(img - prev).max(axis=2) > 24).mean() < 0.002:
            settle.png = png
            return img
        prev = img
    return None


def check_case(case: Case, chromium: str, out: Path, *, load_timeout: float, min_changed: float, say) -> list[dict]:
    """Serve one recording, open it, capture every tab and its blank reference; one row per view. The
    first tab is captured again (every 20 s) until all its views show something or `load_timeout` ends:
    that is how long the viewer takes to load the recording."""
    from agbr_rerun.rrd import writer
    from agbr_rerun.rrd.blueprint import blueprint, tab_names

    ann = case.ann
    preds, weights = list(ann.predictions), list(ann.weights)
    frame = writer.framing(ann.trial, ann.predictions)
    rid = writer.recording_id_for(ann.trial)
    rows: list[dict] = []
    server = Server(case.rrd, out / f"{case.title}.server.log")
    user_dir = Path(tempfile.mkdtemp(prefix="viewer_check_"))
    browser = Browser(chromium, user_dir)

    def capture(tab_index: int, prefix: str) -> tuple[np.ndarray, bytes]:
        bp = blueprint(preds, weights, prefix=prefix, framing=frame, active_tab=tab_index)
        send_blueprint(server.proxy, writer.APP_ID, rid, bp)
        img = settle(browser, 300.0)
        if img is None:
            raise RuntimeError(f"{case.title}: the viewer never settled on tab {tab_index}")
        return img, settle.png

    def measure(tab: str, view: np.ndarray, blank: np.ndarray, path: Path) -> list[dict]:
        top, bottom = viewport(blank)
        out_rows = []
        for name, box in view_boxes(tab, weights).items():
            frac = changed_fraction(view, blank, box, top, bottom)
            out_rows.append(
                {
                    "recording": case.title,
                    "tab": tab,
                    "view": name,
                    "changed": round(frac, 4),
                    "empty": frac < min_changed,
                    "screenshot": str(path),
                }
            )
        return out_rows

    try:
        browser.call("Page.navigate", url=server.page)
        say(f"{case.title}: loading {case.rrd.name} in the web viewer (up to {load_timeout:.0f} s)")
        t0 = time.monotonic()
        for i, tab in enumerate(tab_names(preds, weights)):
            slug = "".join(ch if ch.isalnum() else "_" for ch in tab.lower()).strip("_")
            path = out / f"{case.title}_{i}_{slug}.png"
            view, png = capture(i, "")
            while i == 0 and not recording_drawn(view):
                # until markers and paths are drawn, the recording has not arrived
                if time.monotonic() - t0 > load_timeout:
                    raise RuntimeError(
                        f"{case.title}: the viewer did not show the recording within {load_timeout:.0f} s"
                    )
                say(f"{case.title}: not loaded yet after {time.monotonic() - t0:.0f} s")
                time.sleep(20.0)
                view, png = capture(i, "")
            blank, _ = capture(i, "/__blank__")
            tab_rows = measure(tab, view, blank, path)
            path.write_bytes(png)
            rows += tab_rows
            say(f"{case.title}: {tab}: " + ", ".join(f"{r['view']} {100 * r['changed']:.1f}%" for r in tab_rows))
    finally:
        browser.close()
        server.stop()
        shutil.rmtree(user_dir, ignore_errors=True)
    return rows


def find_chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if path := shutil.which(name):
            return path
    raise SystemExit("viewer-check: no chromium on PATH (Debian: apt-get install -y chromium)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recordings", type=Path, default=ROOT / "recordings")
    ap.add_argument("--demo-dir", type=Path, default=ROOT / "out" / "viewer-demo")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "viewer")
    ap.add_argument("--load-timeout", type=float, default=900.0, help="seconds to wait for the viewer to load")
    ap.add_argument(
        "--min-changed",
        type=float,
        default=0.003,
        help="a view is empty when fewer than this fraction of its pixels differ from the blank layout",
    )
    args = ap.parse_args(argv)
    say = lambda msg: print(f"viewer-check: {msg}", flush=True)  # noqa: E731
    chromium = find_chromium()
    args.out.mkdir(parents=True, exist_ok=True)
    cases = prepare(args.recordings, args.demo_dir, args.out, say)
    rows = []
    for case in cases:
        rows += check_case(
            case, chromium, args.out, load_timeout=args.load_timeout, min_changed=args.min_changed, say=say
        )
    (args.out / "report.json").write_text(json.dumps(rows, indent=1) + "\n")
    empty = [r for r in rows if r["empty"]]
    for r in empty:
        say(f"EMPTY: {r['recording']} / {r['tab']} / {r['view']} ({100 * r['changed']:.2f}% of its pixels drawn)")
    shots = sorted({r["screenshot"] for r in rows})
    say(f"{len(shots)} screenshots in {args.out}, {len(rows)} views checked, {len(empty)} empty")
    return 1 if empty else 0


if __name__ == "__main__":
    sys.exit(main())
