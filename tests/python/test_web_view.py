"""The live view in a real browser: headless Chromium (Debian's `chromium` and
`chromium-driver`, driven through Selenium's WebDriver) opens the page of a real
`usmd serve --demo`, sees the simulations, watches one and sees its canvas draw the robot,
pauses it with a click (the REST status confirms it), creates one from a file, lists and
draws a connected server's simulation, and writes a screenshot (target/web-view.png). Skipped, saying so, where Chromium is not installed
(`.ci/run` installs it and sets USM_REQUIRE_BROWSER, so that there it fails instead)."""

import json
import os
import pathlib
import shutil
import time
import urllib.request

import pytest

from harness import ROOT, Server

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
SCREENSHOT = ROOT / "target" / "web-view.png"

pytestmark = pytest.mark.skipif(
    not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)) and not os.environ.get("USM_REQUIRE_BROWSER"),
    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)",
)


def rest(server: Server, path: str) -> dict:
    with urllib.request.urlopen(server.http + path, timeout=10) as r:
        return json.load(r)


def until(what: str, cond, timeout: float = 20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--window-size=1500,1000", "--no-first-run", "--disable-extensions"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    driver.set_script_timeout(10)
    yield driver
    driver.quit()


# Counts the pixels of the head's orange and the body's blue on a view's canvas.
COUNT_COLOURS = """
const c = document.getElementById(arguments[0]);
if (!c) return null;
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let orange = 0, blue = 0;
for (let i = 0; i < d.length; i += 4) {
  const r = d[i], g = d[i + 1], b = d[i + 2];
  if (r > 230 && g > 120 && g < 160 && b < 60) orange++;
  if (r < 80 && g > 110 && g < 150 && b > 200) blue++;
}
return [orange, blue, c.toDataURL().length, c.toDataURL()];
"""


def test_the_page_shows_steers_and_creates_simulations(tmp_path, browser):
    from selenium.webdriver.common.by import By

    server = Server(tmp_path, ("--demo",))
    try:
        browser.get(server.http + "/")
        assert "usm-sim" in browser.title
        # Every demo simulation is listed.
        sims = until("the demo simulations in the list", lambda: [
            r for r in browser.find_elements(By.CSS_SELECTOR, "#sims tbody tr")] if len(
            browser.find_elements(By.CSS_SELECTOR, "#sims tbody tr")) >= 4 else None)
        names = {r.find_elements(By.TAG_NAME, "td")[1].text for r in sims}
        assert {"paper-case-1", "paper-case-2", "paper-case-3", "paper-case-4"} <= names, names
        listed = rest(server, "/v1/sims")["sims"]
        case1 = next(s["id"] for s in listed if s["name"] == "paper-case-1")

        # Watch paper case 1: its canvas draws the robot, and the drawing moves.
        browser.find_element(By.CSS_SELECTOR, f'#sims input[data-sim="{case1}"]').click()
        canvas = f"top-{case1}"
        first = until("the robot drawn", lambda: (lambda v: v if v and v[0] > 20 and v[1] > 50 else None)(
            browser.execute_script(COUNT_COLOURS, canvas)))
        time.sleep(1.0)
        later = browser.execute_script(COUNT_COLOURS, canvas)
        assert later[3] != first[3], "the canvas did not change in 1 s"
        assert later[0] > 20 and later[1] > 50, later[:3]
        # The plots draw too.
        plots = browser.find_elements(By.CSS_SELECTOR, f'article[data-sim="{case1}"] canvas.plot')
        assert len(plots) == 4

        # Five times real time with the view's control, let it swim onto its path, then the
        # screenshot (README).
        view = browser.find_element(By.CSS_SELECTOR, f'article[data-sim="{case1}"]')
        rtf = view.find_element(By.CSS_SELECTOR, "input.rtf")
        rtf.clear()
        rtf.send_keys("5")
        view.find_element(By.CSS_SELECTOR, 'button[data-action="rate"]').click()
        until("the new rate", lambda: rest(server, f"/v1/sims/{case1}")["real_time_factor"] == 5)
        until("40 s of simulated time", lambda: rest(server, f"/v1/sims/{case1}")["time_s"] > 40, 30)
        time.sleep(0.5)
        SCREENSHOT.parent.mkdir(exist_ok=True)
        assert browser.save_screenshot(str(SCREENSHOT))
        assert SCREENSHOT.stat().st_size > 10_000

        # Pause with a click: REST says paused, and the drawing stops changing.
        view.find_element(By.CSS_SELECTOR, 'button[data-action="pause"]').click()
        until("paused", lambda: rest(server, f"/v1/sims/{case1}")["status"] == "paused")
        time.sleep(0.5)
        a = browser.execute_script(COUNT_COLOURS, canvas)[3]
        time.sleep(0.7)
        assert browser.execute_script(COUNT_COLOURS, canvas)[3] == a, "a paused robot still moves"
        view.find_element(By.CSS_SELECTOR, 'button[data-action="resume"]').click()
        until("running again", lambda: rest(server, f"/v1/sims/{case1}")["status"] == "running")

        # Create one from a file: it is listed and watched.
        before = len(rest(server, "/v1/sims")["sims"])
        browser.find_element(By.ID, "file").send_keys(str(ROOT / "scenarios" / "paper-case-3.json"))
        until("the created simulation", lambda: len(rest(server, "/v1/sims")["sims"]) == before + 1)
        created = [s for s in rest(server, "/v1/sims")["sims"] if s["id"] not in {x["id"] for x in listed}]
        assert created and created[0]["name"] == "paper-case-3", created
        until("its view", lambda: browser.find_elements(By.CSS_SELECTOR, f'article[data-sim="{created[0]["id"]}"]'))

        # A connected server's simulation is listed apart, watchable here, controlled there.
        peer = Server(tmp_path / "peer", ("--zenoh-connect", server.zenoh, "--server-id", "peer"))
        try:
            remote = peer.create(json.loads((ROOT / "scenarios" / "paper-case-2.json").read_text()))["id"]
            row = until("the peer's simulation in the list", lambda: browser.find_elements(
                By.CSS_SELECTOR, f'#peers tbody tr[data-sim="{remote}"]'))
            cells = [td.text for td in row[0].find_elements(By.TAG_NAME, "td")]
            assert cells[1:3] == ["paper-case-2", "peer"], cells
            browser.find_element(By.CSS_SELECTOR, f'#peers input[data-sim="{remote}"]').click()
            until("the peer's robot drawn", lambda: (lambda v: v if v and v[0] > 20 and v[1] > 50 else None)(
                browser.execute_script(COUNT_COLOURS, f"top-{remote}")))
            pause = browser.find_element(By.CSS_SELECTOR, f'article[data-sim="{remote}"] button[data-action="pause"]')
            until("its controls disabled", lambda: not pause.is_enabled())
        finally:
            peer.stop(15)

        # No script errors on the page.
        severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not severe, severe
    finally:
        server.stop(15)
