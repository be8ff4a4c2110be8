"""`make viewer-check`: open recordings in the real Rerun web viewer (headless Chromium, software rendering),
take a screenshot of every tab and fail when a view shows nothing.

For each recording: `rerun --serve-web` serves it on 127.0.0.1; Chromium (driven through the DevTools
protocol over a pipe, so no port and no websocket library) loads the web viewer; then, per tab, a
blueprint that opens that tab (the recording's own layout, `active_tab`) is sent to the viewer through
the same server, and the page is captured to `OUT/<recording>_<n>_<tab>.png`.

A view counts as empty when, inside its rectangle (from the layout's shares, within the viewport found
on the capture), less than `--min-ink` of the pixels differ clearly from the rectangle's background
colour, or (views other than the summary text) less than `--min-colour` of them are coloured. As a
control, the layout pointed at an entity root that does not exist is captured last: all of its views
must come out empty, otherwise the check itself is broken and fails.

Usage: python tools/viewer_check.py [--out out/viewer] [--robots bigant multipod] [--load-timeout 900]
It annotates one BigANT and one Multipod test recording of `recordings/` with models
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
            preexec_fn=fds,  # noqa: PLW1509
            stdout=subprocess.DEVNULL,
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
        except (RuntimeError, OSError, ValueError):  # ValueError: a reply cut off as the browser exits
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


def prepare(recordings: Path, demo_dir: Path, out: Path, say, robots=("bigant", "multipod")) -> list[Case]:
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
    for exp in robots:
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
    the layout's shares (docs/viewer.md): the left column `blueprint.LEFT_SHARES`, the right column the tab."""
    from agbr_rerun.rrd.blueprint import LEFT_SHARES

    boxes = {}
    left = zip(("3D (current stride)", "paths (all strides, from above)", "legend"), LEFT_SHARES)
    y = 0.0
    for name, share in left:
        h = share / sum(LEFT_SHARES)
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


def viewport(img: np.ndarray) -> tuple[int, int]:
    """(top, bottom) pixel rows of the views: below the top bar and above the time panel, found as the rows
    where more than 90 % of the columns change by more than 20 levels from the row above (the full-width
    borders of those panels; the views' own borders span one column only)."""
    H = img.shape[0]
    full = (np.abs(np.diff(img, axis=0)).max(axis=2) > 20).mean(axis=1) > 0.9
    rows = np.flatnonzero(full)
    upper, lower = rows[rows < 0.15 * H], rows[rows > 0.5 * H]
    top = int(upper[-1]) + 1 if len(upper) else int(0.05 * H)
    bottom = int(lower[0]) if len(lower) else int(0.92 * H)
    return top, bottom


def ink_fraction(img: np.ndarray, box, top: int, bottom: int, margin: float = 0.12) -> tuple[float, float]:
    """(ink, colour): fractions of the pixels inside `box` (shrunk by `margin` of its size on every side, which
    leaves out title bars, axis labels and borders) that differ by more than 48 levels from the region's
    background (its most common colour): lines, points, text; and of those that are also coloured (channels
    spread by more than 60: the sources' colours, markers, axes; the UI and its messages are grey). Grid
    lines (~25 levels from the background) count as neither."""
    W = img.shape[1]
    x0, y0, x1, y1 = box
    hh = bottom - top
    X0, X1 = int(W * (x0 + margin * (x1 - x0))), int(W * (x1 - margin * (x1 - x0)))
    Y0, Y1 = int(top + hh * (y0 + margin * (y1 - y0))), int(top + hh * (y1 - margin * (y1 - y0)))
    a = img[Y0:Y1, X0:X1].reshape(-1, 3)
    if not len(a):
        return 0.0, 0.0
    colours, counts = np.unique(a, axis=0, return_counts=True)
    ink = np.abs(a - colours[counts.argmax()]).max(axis=1) > 48
    coloured = ink & ((a.max(axis=1) - a.min(axis=1)) > 60)
    return float(ink.mean()), float(coloured.mean())


def recording_drawn(img: np.ndarray) -> bool:
    """Whether the middle of the left column (3D views; below the top bar and its orange software-rendering
    notice, right of where the sources panel of the welcome screen has its blue selection, above the time
    panel) shows coloured pixels, whose channels spread by more than 80: markers, paths. The UI itself is
    grey, so until the recording's data arrive there are none."""
    H, W = img.shape[:2]
    box = img[int(0.08 * H) : int(0.6 * H), int(0.2 * W) : W // 2]
    return bool(((box.max(axis=2) - box.min(axis=2)) > 80).mean() > 0.001)


def differs(a: np.ndarray, b: np.ndarray, fraction: float = 0.002) -> bool:
    """More than `fraction` of the pixels changed by more than 24 levels."""
    return bool((np.abs(a - b).max(axis=2) > 24).mean() > fraction)


def settle(browser: Browser, timeout: float, *, after: np.ndarray | None = None, interval: float = 3.0):
    """Capture until two captures in a row agree; with `after`, only once a capture differs from `after`
    (the screen before a new layout was sent: until the viewer has switched, the old screen is stable).
    (image, PNG bytes), or None on timeout."""
    t0, prev, switched = time.monotonic(), None, after is None
    while time.monotonic() - t0 < timeout:
        time.sleep(interval)
        png = browser.screenshot()
        img = decode(png)
        switched = switched or differs(img, after)
        if switched and prev is not None and not differs(img, prev):
            return img, png
        prev = img if switched else None
    return None


def check_case(
    case: Case, chromium: str, out: Path, *, load_timeout: float, min_ink: float, min_colour: float, say
) -> list[dict]:
    """Serve one recording and open it. The first tab is what the recording's own embedded layout shows once
    loaded (captured until markers and paths are drawn and two captures agree, up to `load_timeout`); each
    further tab is the same layout with that tab active, sent through the server. Every view's rectangle
    must hold ink (`ink_fraction` ≥ `min_ink`) and, except the summary text, coloured ink (≥ `min_colour`). As a
    control, the same layout pointed at an entity root that
    does not exist is captured last: the check must find every one of its views empty, or it fails."""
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

    def measure(tab: str, img: np.ndarray, path: Path | None, control: bool = False) -> list[dict]:
        top, bottom = viewport(img)
        out_rows = []
        for name, box in view_boxes(tab, weights).items():
            ink, colour = ink_fraction(img, box, top, bottom)
            # the summary is text (grey); every other view draws the sources in their colours
            empty = ink < min_ink or (name != "summary" and colour < min_colour)
            row = {"recording": case.title, "tab": tab, "view": name, "ink": round(ink, 4)}
            row.update({"colour": round(colour, 5), "empty": empty})
            row.update({"control": True} if control else {"screenshot": str(path)})
            out_rows.append(row)
        return out_rows

    try:
        browser.call("Page.navigate", url=server.page)
        say(f"{case.title}: loading {case.rrd.name} in the web viewer (up to {load_timeout:.0f} s)")
        t0 = time.monotonic()
        shown = None
        while shown is None or not recording_drawn(shown[0]):
            if time.monotonic() - t0 > load_timeout:
                raise RuntimeError(f"{case.title}: the viewer did not show the recording within {load_timeout:.0f} s")
            if shown is not None:
                (out / f"{case.title}_loading.png").write_bytes(shown[1])  # what the viewer shows meanwhile
                say(f"{case.title}: not loaded yet after {time.monotonic() - t0:.0f} s")
            shown = settle(browser, max(load_timeout - (time.monotonic() - t0), 10.0))
            if shown is None:
                raise RuntimeError(f"{case.title}: the viewer did not settle within {load_timeout:.0f} s")
        say(f"{case.title}: loaded after {time.monotonic() - t0:.0f} s")
        tabs = tab_names(preds, weights)
        for i, tab in enumerate(tabs):
            if i > 0:
                bp = blueprint(preds, weights, framing=frame, active_tab=i)
                send_blueprint(server.proxy, writer.APP_ID, rid, bp)
                shown = settle(browser, 300.0, after=shown[0])
                if shown is None:
                    raise RuntimeError(f"{case.title}: the viewer never showed tab {tab!r}")
            slug = "".join(ch if ch.isalnum() else "_" for ch in tab.lower()).strip("_")
            path = out / f"{case.title}_{i}_{slug}.png"
            path.write_bytes(shown[1])
            tab_rows = measure(tab, shown[0], path)
            rows += tab_rows
            say(
                f"{case.title}: {tab}: "
                + ", ".join(f"{r['view']} {100 * r['ink']:.2f}% ({100 * r['colour']:.2f}%)" for r in tab_rows)
            )
        # the control: nothing to draw, so every view must count as empty
        send_blueprint(server.proxy, writer.APP_ID, rid, blueprint(preds, weights, prefix="/__none__", framing=frame))
        blank = settle(browser, 300.0, after=shown[0])
        if blank is None:
            raise RuntimeError(f"{case.title}: the viewer never showed the empty control layout")
        (out / f"{case.title}_control_empty.png").write_bytes(blank[1])
        control = measure(tabs[0], blank[0], None, control=True)
        rows += control
        say(
            f"{case.title}: control (no data): "
            + ", ".join(f"{r['view']} {100 * r['ink']:.2f}% ({100 * r['colour']:.2f}%)" for r in control)
        )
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
    ap.add_argument("--robots", nargs="+", default=["bigant", "multipod"], help="experiments to check")
    ap.add_argument("--load-timeout", type=float, default=900.0, help="seconds to wait for the viewer to load")
    ap.add_argument(
        "--min-ink",
        type=float,
        default=0.003,
        help="a view is empty when less than this fraction of its pixels differ from its background",
    )
    ap.add_argument(
        "--min-colour",
        type=float,
        default=0.0005,
        help="a view other than the summary is empty when less than this fraction of its pixels is coloured ink",
    )
    args = ap.parse_args(argv)
    say = lambda msg: print(f"viewer-check: {msg}", flush=True)  # noqa: E731
    chromium = find_chromium()
    args.out.mkdir(parents=True, exist_ok=True)
    cases = prepare(args.recordings, args.demo_dir, args.out, say, args.robots)
    rows = []
    for case in cases:
        rows += check_case(
            case,
            chromium,
            args.out,
            load_timeout=args.load_timeout,
            min_ink=args.min_ink,
            min_colour=args.min_colour,
            say=say,
        )
    (args.out / "report.json").write_text(json.dumps(rows, indent=1) + "\n")
    views = [r for r in rows if not r.get("control")]
    empty = [r for r in views if r["empty"]]
    blind = [r for r in rows if r.get("control") and not r["empty"]]
    for r in empty:
        say(f"EMPTY: {r['recording']} / {r['tab']} / {r['view']} ({100 * r['ink']:.2f}% of its pixels drawn)")
    for r in blind:
        say(f"CHECK BROKEN: {r['recording']} / control / {r['view']} has {100 * r['ink']:.2f}% ink with no data")
    shots = sorted({r["screenshot"] for r in views})
    say(f"{len(shots)} screenshots in {args.out}, {len(views)} views checked, {len(empty)} empty")
    return 1 if empty or blind else 0


if __name__ == "__main__":
    sys.exit(main())
