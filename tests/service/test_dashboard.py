"""The dashboard in a real headless Chromium (Debian's), driven by Playwright."""

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from efiln import physics, trajectories
from tests.service.conftest import http, running_service

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (apt-get install chromium)"
)


@pytest.fixture
def server(models_dir, tmp_path):
    site = {"EFILN_SITE_ORIGIN": "59.91,10.75,35", "EFILN_SITE_HEADING_DEG": "37.5"}
    with running_service(models_dir, tmp_path, **site) as (url, _):
        yield url


def post_track(url, target, start, n=150, noise=0.05):
    domain = physics.Domain()
    times, truth = trajectories.fly(trajectories.spiral, domain, 1.5, 10.0)
    fields = physics.add_noise(physics.field(physics.paper_layout(), truth[:n]), noise, np.random.default_rng(0))
    readings = [{"t": start + t, "field": f} for t, f in zip(times[:n].tolist(), fields.tolist(), strict=False)]
    assert (
        http.post(
            f"{url}/v1/targets/{target}/fixes", json={"readings": readings, "noise": noise}, timeout=30
        ).status_code
        == 201
    )


def test_dashboard_draws_live_and_stale_targets(server):
    from playwright.sync_api import sync_playwright

    now = time.time()
    post_track(server, "auv-live", now - 15.0)  # its last fix is about now
    post_track(server, "auv-old", now - 3600.0)  # an hour ago: stale
    # auv-live's autopilot reports its attitude: the newest yaw near the last fix is its heading
    samples = [{"t": now - 2.0 + 0.5 * i, "attitude": [2.0, -1.0, 100.0 + 10 * i]} for i in range(3)]
    assert http.post(f"{server}/v1/targets/auv-live/aiding", json={"samples": samples}).status_code == 201
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        # The page's CSP forbids eval, which Playwright's waits use; the header itself is checked below.
        page = browser.new_context(viewport={"width": 1200, "height": 900}, bypass_csp=True).new_page()
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.on("console", lambda m: m.type == "error" and errors.append(m.text))
        response = page.goto(server)
        assert "frame-ancestors 'none'" in response.headers["content-security-policy"]
        page.wait_for_selector('tr[data-target="auv-live"]', timeout=15_000)
        page.wait_for_function(
            "window.efilnDrawn && window.efilnDrawn['auv-old'] && window.efilnDrawn['auv-old'].filtered > 0"
        )
        drawn = page.evaluate("window.efilnDrawn")
        assert {k: drawn["auv-live"][k] for k in ("raw", "filtered", "smoothed")} == {
            "raw": 150,
            "filtered": 150,
            "smoothed": 0,
        }
        assert page.get_attribute('tr[data-target="auv-live"]', "class") == "live"
        assert page.get_attribute('tr[data-target="auv-old"]', "class") == "stale"
        # the fix column applies the validity rule (a stale target has no fix)
        assert page.inner_text('tr[data-target="auv-live"] td:last-child') == "valid"
        assert page.inner_text('tr[data-target="auv-old"] td:last-child') == "no fix"
        # with a site: lat/lon and depth beside x, y, z; the heading from the aiding where there is one
        last = http.get(f"{server}/v1/targets/auv-live/latest").json()
        page.wait_for_function("Math.abs(window.efilnDrawn['auv-live'].heading - 120) < 1e-9", timeout=10_000)
        cells = page.locator('tr[data-target="auv-live"] td').all_inner_texts()
        assert cells[2] == f"{last['geo']['lat']:.7f}, {last['geo']['lon']:.7f}"
        assert cells[3] == f"{last['geo']['depth']:.2f}" and cells[4] == "120.0"
        assert page.locator('tr[data-target="auv-old"] td').all_inner_texts()[4] == "–"
        assert page.locator("th.geo").first.is_visible()
        # each served version's drift window (no reading with a depth yet: nothing judged)
        page.wait_for_selector('#fit tr[data-model="efiln@2"]', timeout=15_000)
        assert page.inner_text('#fit tr[data-model="efiln@2"] .badge') == "no depth yet"
        assert page.locator("#fit tbody tr").count() == 2
        # both views have the track drawn in the live target's colour (#4cc9f0 or the second one)
        painted = page.evaluate("""() => ['plan', 'side'].map(id => {
            const c = document.getElementById(id), d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i + 3] > 0) n++; return n; })""")
        assert all(n > 2000 for n in painted), painted
        # the smoothed toggle draws each track's last minute smoothed (all 15 s of auv-live's)
        page.check("#smoothed")
        page.wait_for_function("window.efilnDrawn['auv-live'].smoothed === 150", timeout=10_000)
        # the tracks come pushed by the every-target stream, one per kind: a new batch appears without a reload
        page.wait_for_function("window.efilnLive && window.efilnLive.raw && window.efilnLive.filtered")
        post_track(server, "auv-live", now + 5.0, n=10)
        page.wait_for_function("window.efilnDrawn['auv-live'].raw === 160", timeout=10_000)
        page.wait_for_function("window.efilnStreamed >= 20", timeout=10_000)  # its 10 raw and 10 filtered fixes
        shot = os.environ.get("EFILN_DASHBOARD_SCREENSHOT")
        if shot:
            page.screenshot(path=shot, full_page=True)
        browser.close()
    assert errors == []
