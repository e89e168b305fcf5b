"""The live dashboard as a person sees it: the served Rerun web viewer in a headless browser.

:class:`Viewer` opens the mirror's web-viewer URL in headless Chromium (the system's
``chromium``, driven through Playwright's Python API; ``pip install playwright``, no browser
download), takes screenshots, and measures the viewer's lag behind real time from what the
viewer itself holds: :meth:`Viewer.lag` asks the page's viewer handle for its recording
(``save_recording()``, the .rrd bytes of what it has ingested), reads it back with
``rerun.chunk.RrdReader`` and returns now minus the newest ``stamp`` in it.  That is the
delay from a message's send time to the moment the viewer has it in its store, the network
and the viewer's ingestion included (not the time to draw it, one frame more).

:func:`rendered` judges a screenshot by its pixels: a dashboard shows the series colours of
:mod:`adp_service.dashboard` on the viewer's dark panels; a blank or loading page does not.
Used by the browser test and ``bench/loop_under_load.py``.
"""

from __future__ import annotations

import base64
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Viewer", "Rendered", "rendered", "chromium_path", "BROWSER_ARGS", "LLVMPIPE_ARGS"]

BROWSER_ARGS = [
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]
"""Software WebGL: the viewer renders without a GPU (it shows a "Software rasterizer" badge).
WebGL2 through ANGLE on SwiftShader's Vulkan (headless Chromium has no WebGPU here)."""

LLVMPIPE_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=gl-egl", "--ignore-gpu-blocklist"]
"""WebGL2 through ANGLE on Mesa's llvmpipe (OpenGL ES 3.2, LLVM-compiled, threaded) instead."""

_RENDERER_JS = """() => {
  const g = document.createElement("canvas").getContext("webgl2");
  if (!g) return "no WebGL2";
  const e = g.getExtension("WEBGL_debug_renderer_info");
  return (e ? g.getParameter(e.UNMASKED_RENDERER_WEBGL) : g.getParameter(g.RENDERER)) +
    (navigator.gpu ? " (WebGPU available)" : " (no WebGPU)");
}"""

_SAVE_JS = """() => {
  const h = window._handle;
  if (!h) return null;
  let b;
  try { b = h.save_recording(); } catch (e) { return "error: " + e; }
  let s = "";
  for (let i = 0; i < b.length; i += 0x8000)
    s += String.fromCharCode.apply(null, b.subarray(i, i + 0x8000));
  return btoa(s);
}"""


PAGE_TIMEOUT = 180.0
"""Seconds a screenshot or a question to the page may take (Playwright's default is 30)."""


_FRAMES_JS = """() => {
  if (window.__adp_frames === undefined) {
    window.__adp_frames = 0;
    const f = () => { window.__adp_frames++; requestAnimationFrame(f); };
    requestAnimationFrame(f);
  }
  return window.__adp_frames;
}"""


def chromium_path() -> str | None:
    """The system Chromium (Debian's ``chromium``), or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Viewer:
    """The web viewer at ``url`` in headless Chromium; close it (or use ``with``) to end the
    browser."""

    def __init__(
        self,
        url: str,
        width: int = 1600,
        height: int = 1000,
        args: list[str] | None = None,
        scale: float = 1.0,
    ):
        """``args``: Chromium's flags (default :data:`BROWSER_ARGS`); ``scale``: the device
        pixel ratio (0.5 draws a quarter of the pixels in the same layout)."""
        try:
            from playwright.sync_api import sync_playwright
        except ImportError:
            raise RuntimeError(
                "the browser check needs playwright: pip install playwright "
                "(and the system's chromium: apt-get install chromium)"
            ) from None
        exe = chromium_path()
        if exe is None:
            raise RuntimeError("no chromium on PATH: apt-get install chromium")
        self.console: list[str] = []
        self._pw = sync_playwright().start()
        try:
            flags = BROWSER_ARGS if args is None else args
            self.browser = self._pw.chromium.launch(executable_path=exe, args=flags)
            self.page = self.browser.new_page(
                viewport={"width": width, "height": height}, device_scale_factor=scale
            )
            # a viewer drawing a frame a second on a loaded host answers late, not never
            self.page.set_default_timeout(PAGE_TIMEOUT * 1000.0)
            self.page.on("console", lambda m: self.console.append(f"{m.type}: {m.text[:200]}"))
            self.opened = time.time()
            self.page.goto(url, timeout=60_000)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def pid(self) -> int | None:
        """The browser process's pid (Playwright's launched Chromium), for scheduling checks."""
        proc = getattr(getattr(self.browser, "_impl_obj", None), "_browser_process", None)
        return getattr(proc, "pid", None)

    def wait(self, seconds: float) -> None:
        self.page.wait_for_timeout(seconds * 1000.0)

    def ready(self) -> bool:
        """Whether the viewer's handle exists (its wasm has loaded and started)."""
        return bool(self.page.evaluate("() => !!window._handle"))

    def renderer(self) -> str:
        """The page's WebGL2 renderer, e.g. ``ANGLE (Google, Vulkan 1.3.0 (SwiftShader ...``."""
        return str(self.page.evaluate(_RENDERER_JS))

    def frames(self) -> int:
        """Animation frames the page has had since the first call (requestAnimationFrame
        callbacks): their rate is how often the page's main thread, where the viewer takes in
        data and draws, comes free."""
        return int(self.page.evaluate(_FRAMES_JS))

    def screenshot(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(path))
        return path

    def recording(self) -> bytes | None:
        """The .rrd bytes of the viewer's active recording, or None before it has one."""
        got = self.page.evaluate(_SAVE_JS)
        if not got or got.startswith("error: "):
            return None
        return base64.b64decode(got)

    def lag(self, timeline: str = "stamp") -> tuple[float, int] | None:
        """(now - the newest ``timeline`` time the viewer holds (s), rows it holds), or None.

        ``now`` is taken when the page is asked, before the recording is encoded.
        """
        t_ask = time.time()
        data = self.recording()
        if not data:
            return None
        try:
            newest, rows = _newest(data, timeline)
        except ValueError:  # "No recording store found": the viewer has no recording yet
            return None
        return (None, rows) if newest is None else (t_ask - newest, rows)

    def close(self) -> None:
        """End the browser and Playwright's driver (every process they started)."""
        browser = getattr(self, "browser", None)
        for fn in (getattr(browser, "close", None), getattr(self._pw, "stop", None)):
            if fn is not None:
                try:
                    fn()
                except Exception:  # already gone
                    pass


def _newest(data: bytes, timeline: str) -> tuple[float | None, int]:
    """The newest time on ``timeline`` (s) in an .rrd held in memory, and the rows it has."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    newest, rows = None, 0
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "viewer.rrd"
        p.write_bytes(data)
        for ch in RrdReader(p).stream():
            if ch.is_static or timeline not in ch.timeline_names:
                continue
            rows += ch.num_rows
            col = ch.to_record_batch().column(timeline)
            ns = pc.max(col.cast(pa.int64())).as_py()  # timestamps and durations both in ns
            if ns is not None:
                newest = ns / 1e9 if newest is None or ns / 1e9 > newest else newest
    return newest, rows


@dataclass(frozen=True)
class Rendered:
    """What a screenshot shows: ``ok`` when it is the drawn dashboard (its panels, not a blank
    or loading page), ``data`` when the panels also show the run's series and points.

    ``colored``: fraction of pixels in a strong colour (plot lines, points: the series colours);
    ``distinct``: coarse colours (4 bits a channel) covering at least 0.05 % of the image;
    ``background``: fraction of the most common coarse colour (the panels' background: a
    blank page is nearly all of it, a drawn dashboard well under).
    """

    ok: bool
    data: bool
    colored: float
    distinct: int
    background: float
    why: str


def rendered(
    png: str | Path,
    min_colored: float = 0.002,
    min_distinct: int = 12,
    max_background: float = 0.97,
) -> Rendered:
    """Judge a screenshot of the viewer by its pixels (see :class:`Rendered`)."""
    import numpy as np
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    px = a.reshape(-1, 3)
    chroma = px.max(axis=1) - px.min(axis=1)
    colored = float(np.mean((chroma > 80) & (px.max(axis=1) > 100)))
    coarse = (px[:, 0] >> 4) * 256 + (px[:, 1] >> 4) * 16 + (px[:, 2] >> 4)
    counts = np.bincount(coarse, minlength=4096)
    distinct = int(np.sum(counts >= 0.0005 * len(px)))
    background = float(counts.max() / len(px))
    why = []
    if distinct < min_distinct:
        why.append(f"{distinct} distinct colours < {min_distinct}")
    if background > max_background:
        why.append(f"background {background:.3f} > {max_background}: a nearly blank page")
    data = not why and colored >= min_colored
    if not why and not data:
        text = f"the dashboard's panels without data (colored {colored:.4f} < {min_colored})"
    else:
        text = "; ".join(why) or "the dashboard with data"
    return Rendered(not why, data, colored, distinct, background, text)
