"""``rig preview`` in a real browser: headless Chromium (Debian's package) driven by Playwright, a real
``python -m rig.cli preview`` subprocess on a simulated session with file sources, and the simulated pulse light
on a pty whose LED the preview's cameras draw (``--sim-led``), so a Fire shows as light in both views.

Screenshots go to ``$RIG_PREVIEW_ARTIFACTS`` (default ``tests/artifacts/preview/``, ignored by git).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import pytest
import yaml

from rig.pulselight.client import PulseLightClient
from rig.sim.pulse_device import SimulatedPulseLight, simulated_pulse_light

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(os.environ.get("RIG_PREVIEW_ARTIFACTS", REPO / "tests" / "artifacts" / "preview"))
COMMENT = "# lab note: the LED stands low on the left wall (keep this comment)"

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install "
                                                          "chromium; .ci/run installs it): no browser to test in")


@dataclass
class Preview:
    proc: subprocess.Popen[str]
    url: str
    base: str
    token: str
    session: Path
    dev: SimulatedPulseLight
    out: list[str]
    err: list[str]


def _ctrl_c_as_in_a_terminal() -> None:
    """In the child: SIGINT at its default (a backgrounded test run inherits it ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _collect(stream: IO[str] | None, lines: list[str]) -> None:
    assert stream is not None
    for line in stream:
        lines.append(line)


def _files(folder: Path) -> dict[str, float]:
    return {str(p.relative_to(folder)): p.stat().st_mtime for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def preview(sim_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Preview]:
    root = tmp_path_factory.mktemp("preview")
    session = root / "lab"
    shutil.copytree(sim_session, session, ignore=shutil.ignore_patterns("processed"))
    path = session / "session.yaml"
    data = yaml.safe_load(path.read_text())
    data["cameras"]["wall"]["source"] = data["takes"][0]["wall"]
    data["cameras"]["ceiling"]["source"] = data["takes"][0]["ceiling"]
    led = root / "led.state"
    import torch

    from model import build_model
    from model.checkpoint import save_checkpoint

    torch.manual_seed(2)  # an untrained PAC-Net: what it tracks is noise, but it tracks live
    ckpt = root / "run" / "best.pt"
    ckpt.parent.mkdir()
    save_checkpoint(ckpt, model=build_model("pacnet", warmup=4, hidden=8, backbone_width=8), optimizer=None,
                    scheduler=None, epoch=1, step=1, config={}, metrics={}, best={})
    with simulated_pulse_light(led_file=led) as dev:
        data["pulse_light"].update(port=dev.port, pulses=1, pulse_s=0.3)
        text = yaml.safe_dump(data, sort_keys=False, width=4096, default_flow_style=None)
        # Comments and a layout to keep: one line of its own, one after a value.
        text = text.replace("cameras:\n", f"{COMMENT}\ncameras:\n", 1)
        text = re.sub(r"(\n  ceiling:\n(?:    .*\n)*?    pulse_roi_px:.*)\n",
                      r"\1   # where the ceiling sees the LED\n", text, count=1)
        path.write_text(text)
        before = _files(root)
        env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "preview", str(session), "--port", "0",
                                 "--sim-led", str(led), "--model", str(ckpt.parent)], cwd=root, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=_ctrl_c_as_in_a_terminal)
        out: list[str] = []
        err: list[str] = []
        readers = [threading.Thread(target=_collect, args=(s, lines), daemon=True)
                   for s, lines in ((proc.stdout, out), (proc.stderr, err))]
        for r in readers:
            r.start()
        deadline = time.monotonic() + 30
        url = ""
        while time.monotonic() < deadline and not url:
            assert proc.poll() is None, "".join(err)
            url = next((line.strip() for line in out if line.startswith("http://")), "")
            time.sleep(0.05)
        assert url, f"no URL printed: {''.join(out)} {''.join(err)}"
        base, token = url.split("/?token=")
        yield Preview(proc, url, base, token, session, dev, out, err)
        # Ctrl-C: a real SIGINT to the subprocess; it stops cleanly, releasing the cameras and the serial port.
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=20)
        for r in readers:
            r.join(timeout=5)
        stdout, stderr = "".join(out), "".join(err)
        assert proc.returncode == 0, stderr
        assert "Traceback" not in stderr + stdout
        assert "cameras and pulse light released" in stdout
        with PulseLightClient(dev.port, timeout_s=1.0, boot_s=0.0) as client:  # the port is free again
            client.ping()
        # Nothing but the session folder's session.yaml (and its lock file) was written.
        changed = {k for k, t in _files(root).items() if before.get(k) != t} - {"led.state"}
        assert changed <= {"lab/session.yaml", "lab/.lock"}, changed


def _request(p: Preview, path: str, *, method: str = "GET", token: bool = True, body: Any = None) -> tuple[int, str]:
    url = p.base + path + (("&" if "?" in path else "?") + f"token={p.token}" if token else "")
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read().decode(errors="replace")
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode(errors="replace")


@pytest.fixture(scope="module")
def page(preview: Preview) -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install "
                                                                 "'.[test]')")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        pg = browser.new_page(viewport={"width": 1500, "height": 1000})
        pg.goto(preview.url)
        pg.wait_for_function("() => Object.values(window.previewState.cameras).every(c => c.info && c.frames > 3)",
                             timeout=20000)
        yield pg
        browser.close()


def _state(page: Any) -> Any:
    return page.evaluate("() => JSON.parse(JSON.stringify(window.previewState))")


def test_frames_change_in_both_views_with_the_marker_overlay(page: Any) -> None:
    first = {cam: page.locator(f"#{cam}-frame").screenshot() for cam in ("wall", "ceiling")}
    seq0 = {cam: c["seq"] for cam, c in _state(page)["cameras"].items()}
    page.wait_for_function(f"() => window.previewState.cameras.wall.seq > {seq0['wall'] + 2} && "
                           f"window.previewState.cameras.ceiling.seq > {seq0['ceiling'] + 2}", timeout=10000)
    for cam in ("wall", "ceiling"):
        assert page.locator(f"#{cam}-frame").screenshot() != first[cam], f"the {cam} view did not change"
    # The head board's markers, with their ids, drawn over the ceiling view (cyan outlines on the overlay).
    page.wait_for_function("() => (window.previewState.cameras.ceiling.info.overlay || {markers: []}).markers.length"
                           " > 0", timeout=10000)
    cyan = page.evaluate("""() => { const c = document.getElementById('ceiling-overlay');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i] < 60 && d[i + 1] > 200 && d[i + 2] > 200 && d[i + 3] > 0) n++;
        return n; }""")
    assert cyan > 20
    info = page.inner_text("#ceiling-info")
    assert "markers" in info and "sharpness" in info and "module" in info
    assert "board x" in info  # intrinsics and room.yaml exist: the board's room position shows
    assert "clipped" not in page.inner_text("#wall-info")  # histogram text is drawn on its canvas
    page.screenshot(path=str(ARTIFACTS / "preview_views.png"), full_page=True)


def test_model_tracks_live_on_the_room_map_next_to_the_head_board(page: Any) -> None:
    page.wait_for_function("() => document.getElementById('tracking').style.display === '' && "
                           "document.getElementById('track-info').textContent.includes('cm RMS')", timeout=20000)
    info = page.inner_text("#track-info")
    assert "model (orange)" in info and "head board (cyan)" in info and "warming up" not in info
    page.locator("#tracking").screenshot(path=str(ARTIFACTS / "preview_tracking.png"))


def test_fire_shows_the_pulse_in_both_traces(page: Any, preview: Preview) -> None:
    n_before = len(preview.dev.pulses)
    t0 = page.evaluate("() => Math.max(...Object.values(window.previewState.cameras).map(c => c.since))")
    page.click("#fire")
    page.wait_for_function("() => window.previewState.fired.length > 0", timeout=10000)
    time.sleep(1.0)  # the pulse (0.3 s) and a few frames after it

    def peak_rise(cam: str) -> float:
        trace = _state(page)["cameras"][cam]["trace"]
        before = [b for t, b in trace if t <= t0]
        after = [b for t, b in trace if t > t0]
        assert before and after, cam
        return max(after) - sorted(before)[len(before) // 2]

    page.wait_for_function("() => Object.values(window.previewState.cameras).every(c => c.trace.length > 10)")
    assert len(preview.dev.pulses) == n_before + 1  # one mark went through the serial driver
    for cam in ("wall", "ceiling"):
        assert peak_rise(cam) > 20, f"the pulse did not show in the {cam} pulse trace"
    page.screenshot(path=str(ARTIFACTS / "preview_fire.png"), full_page=True)


def test_drawn_pulse_box_is_saved_in_full_resolution_with_comments_kept(page: Any, preview: Preview) -> None:
    path = preview.session / "session.yaml"
    text_before = path.read_text()
    page.check("input[name=kind][value=pulse_roi]")
    page.locator("#ceiling-overlay").scroll_into_view_if_needed()
    box = page.locator("#ceiling-overlay").bounding_box()
    assert box is not None
    scale = page.evaluate("() => document.getElementById('ceiling-frame').clientWidth") / 640  # full width: 640 px
    a, b = (100.0, 50.0), (160.0, 110.0)  # in the picture's px
    page.evaluate("() => { document.getElementById('msg').textContent = ''; }")
    hit = page.evaluate(f"() => document.elementFromPoint({box['x'] + a[0]}, {box['y'] + a[1]}).id")
    assert hit == "ceiling-overlay", (hit, box)
    page.mouse.move(box["x"] + a[0], box["y"] + a[1])
    page.mouse.down()
    page.mouse.move(box["x"] + 130, box["y"] + 80)
    page.mouse.move(box["x"] + b[0], box["y"] + b[1])
    page.mouse.up()
    page.wait_for_function("() => document.getElementById('msg').textContent.length > 0", timeout=10000)
    assert page.inner_text("#msg").startswith("saved cameras.ceiling.pulse_roi_px"), page.inner_text("#msg")
    x0, y0, x1, y1 = (round(v / scale) for v in (a[0], a[1], b[0], b[1]))
    drawn = [x0, y0, x1 - x0, y1 - y0]  # 133, 67, 80, 80 on the 640 x 480 image shown 480 px wide
    data = yaml.safe_load(path.read_text())
    expected = data["cameras"]["ceiling"]["pulse_roi_px"]
    # Full-resolution px, not the picture's: within the 1 px the browser rounds a mouse position to (1 / scale).
    assert all(isinstance(v, int) for v in expected)
    assert max(abs(g - d) for g, d in zip(expected, drawn, strict=True)) <= 1.0 / scale + 1e-9, (expected, drawn)
    text = path.read_text()
    assert COMMENT in text
    assert f"pulse_roi_px: {expected}".replace("'", "") in text and "# where the ceiling sees the LED" in text
    # Every other line as it was.
    changed = [(x, y) for x, y in zip(text_before.splitlines(), text.splitlines(), strict=True) if x != y]
    assert len(changed) == 1 and "pulse_roi_px" in changed[0][0]
    page.wait_for_function(f"() => JSON.stringify(window.previewState.cameras.ceiling.pulse_roi_px) == "
                           f"'{json.dumps(expected).replace(' ', '')}'", timeout=5000)
    page.locator("#cam-ceiling").screenshot(path=str(ARTIFACTS / "preview_pulse_box.png"))


def test_requests_without_the_token_are_refused(preview: Preview) -> None:
    text = (preview.session / "session.yaml").read_text()
    pulses = len(preview.dev.pulses)
    for path, method, body in (("/", "GET", None), ("/api/state", "GET", None), ("/stream/wall/frame", "GET", None),
                               ("/api/fire", "POST", {}),
                               ("/api/region", "POST", {"camera": "wall", "kind": "pulse_roi",
                                                        "points": [[0, 0], [5, 5]]})):
        status, reply = _request(preview, path, method=method, token=False, body=body)
        assert status == 403, (path, status)
        assert "token" in reply
    status, _ = _request(preview, "/api/fire?token=wrong", method="POST", token=False, body={})
    assert status == 403
    time.sleep(0.5)
    assert len(preview.dev.pulses) == pulses
    assert (preview.session / "session.yaml").read_text() == text
    # A region the schema refuses is refused with the key, and session.yaml stays as it was.
    status, reply = _request(preview, "/api/region", method="POST",
                             body={"camera": "wall", "kind": "pulse_roi", "points": [[3, 3], [3, 9]]})
    assert status == 400 and "empty" in reply
    assert (preview.session / "session.yaml").read_text() == text


def test_settings_are_applied_read_back_and_saved_and_checks_have_verdicts(preview: Preview) -> None:
    path = preview.session / "session.yaml"
    before = path.read_text()
    status, reply = _request(preview, "/api/settings", method="POST",
                             body={"camera": "wall", "settings": {"exposure_ms": 12.5}, "save": False})
    assert status == 200, reply
    got = json.loads(reply)
    names = {r["name"]: r for r in got["readback"]}
    assert names["exposure_ms"]["asked"] == 12.5 and "not applicable to a video file" in names["exposure_ms"]["note"]
    assert path.read_text() == before  # applied, not saved
    status, reply = _request(preview, "/api/settings", method="POST",
                             body={"camera": "wall", "settings": {"exposure_ms": 12.5, "gain": 1.5}, "save": True})
    assert status == 200 and json.loads(reply)["saved"], reply
    data = yaml.safe_load(path.read_text())
    assert data["cameras"]["wall"]["settings"]["exposure_ms"] == 12.5
    assert data["cameras"]["wall"]["settings"]["gain"] == 1.5
    assert COMMENT in path.read_text()
    status, reply = _request(preview, "/api/settings", method="POST",
                             body={"camera": "wall", "settings": {"exposure_ms": -1}, "save": True})
    assert status == 400 and "cameras.wall.settings.exposure_ms" in reply
    status, reply = _request(preview, "/api/state")
    readback = {r["name"]: r for r in json.loads(reply)["cameras"]["wall"]["readback"]}
    assert readback["exposure_ms"]["asked"] == 12.5  # the refused value never reached the camera
    status, reply = _request(preview, "/api/checks", method="POST", body={})
    checks = {c["name"]: c for c in json.loads(reply)["checks"]}
    assert {"wall settings", "ceiling settings", "wall rate", "ceiling rate", "disk", "head board"} <= set(checks)
    assert all(isinstance(c["ok"], bool) and c["message"] for c in checks.values())


def test_wall_crop_by_four_corners_is_saved_in_full_resolution(page: Any, preview: Preview) -> None:
    path = preview.session / "session.yaml"
    page.evaluate("() => { document.getElementById('msg').textContent = ''; }")
    page.check("input[name=kind][value=crop_quad]")
    page.locator("#wall-overlay").scroll_into_view_if_needed()
    box = page.locator("#wall-overlay").bounding_box()
    assert box is not None
    scale = page.evaluate("() => document.getElementById('wall-frame').clientWidth") / 128  # the wall: 128 px wide
    corners = [(60.0, 30.0), (300.0, 40.0), (290.0, 260.0), (70.0, 250.0)]  # TL, TR, BR, BL in the picture's px
    for x, y in corners:
        page.mouse.click(box["x"] + x, box["y"] + y)
    page.wait_for_function("() => document.getElementById('msg').textContent.length > 0", timeout=10000)
    assert page.inner_text("#msg").startswith("saved cameras.wall.crop"), page.inner_text("#msg")
    quad = yaml.safe_load(path.read_text())["cameras"]["wall"]["crop"]["quad_px"]
    for (gx, gy), (x, y) in zip(quad, corners, strict=True):
        assert abs(gx - x / scale) <= 1.0 / scale + 0.1 and abs(gy - y / scale) <= 1.0 / scale + 0.1
    assert COMMENT in path.read_text()
    page.locator("#cam-wall").screenshot(path=str(ARTIFACTS / "preview_wall_crop.png"))
