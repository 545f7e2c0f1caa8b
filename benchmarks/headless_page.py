"""Open the preview page in headless Chromium for some seconds (a viewer pulling both views), in its own process.

    python benchmarks/headless_page.py URL SECONDS   -> prints one JSON line: frames the page showed per camera

Run as a separate process so that the browser's work is not counted in the measured process's CPU.
"""

from __future__ import annotations

import json
import shutil
import sys
import time

from playwright.sync_api import sync_playwright


def main() -> int:
    url, seconds = sys.argv[1], float(sys.argv[2])
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1400, "height": 1600})
        page.goto(url)
        page.wait_for_function("() => Object.values(window.previewState.cameras).every(c => c.info)", timeout=30000)
        shown = ("() => Object.fromEntries(Object.entries(window.previewState.cameras)"
                 ".map(([k, c]) => [k, c.shown || 0]))")
        first = page.evaluate(shown)
        print("ready", flush=True)
        time.sleep(seconds)
        last = page.evaluate(shown)
        signal_ok = page.evaluate("() => document.getElementById('wall-signal').naturalWidth > 0")
        browser.close()
    print(json.dumps({"pictures_per_s": {k: round((last[k] - first[k]) / seconds, 2) for k in last},
                      "signal_view": signal_ok}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
