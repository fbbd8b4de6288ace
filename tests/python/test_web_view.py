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
    from selenium.common.exceptions import StaleElementReferenceException

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            v = cond()
        except StaleElementReferenceException:
            # The page rebuilds its lists every second: an element found may be replaced
            # before it is read; find it again.
            v = None
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def click(browser, css: str):
    """Clicks an element of the page's lists, found again if the page replaced it first."""
    from selenium.webdriver.common.by import By

    until(f"a click on {css}", lambda: browser.find_element(By.CSS_SELECTOR, css).click() or True)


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
        # (The names are read in one script: the list is rebuilt every second.)
        names = set(until("the demo simulations in the list", lambda: (lambda n: n if len(n) >= 4 else None)(
            browser.execute_script(
                "return [...document.querySelectorAll('#sims tbody tr')].map(r => r.cells[1].textContent)"))))
        assert {"paper-case-1", "paper-case-2", "paper-case-3", "paper-case-4"} <= names, names
        listed = rest(server, "/v1/sims")["sims"]
        case1 = next(s["id"] for s in listed if s["name"] == "paper-case-1")

        # Watch paper case 1: its canvas draws the robot, and the drawing moves.
        click(browser, f'#sims input[data-sim="{case1}"]')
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
            cells = until("the peer's row read", lambda: [td.text for td in browser.find_element(
                By.CSS_SELECTOR, f'#peers tbody tr[data-sim="{remote}"]').find_elements(By.TAG_NAME, "td")])
            assert cells[1:3] == ["paper-case-2", "peer"], cells
            click(browser, f'#peers input[data-sim="{remote}"]')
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


def post(server: Server, path: str, body: dict | None = None) -> dict:
    data = json.dumps(body).encode() if body is not None else None
    headers = {"content-type": "application/json"} if body is not None else {}
    req = urllib.request.Request(server.http + path, data=data, headers=headers, method="POST")
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.load(r)


def drawn(browser, sim: str):
    """The robot's orange and blue pixels on the view of `sim`, once there are enough."""
    v = browser.execute_script(COUNT_COLOURS, f"top-{sim}")
    return v if v and v[0] > 20 and v[1] > 50 else None


def test_a_link_opens_the_page_watching_its_simulations_and_replays(tmp_path, browser):
    """Issue 22: `/#watch=ID[,ID2]` on a fresh page (no earlier watch in its storage) watches
    those simulations and replays without a click, shows an unknown id as not found, and the
    hash follows ticks, unticks and a new hash."""
    from selenium.webdriver.common.by import By

    server = Server(tmp_path, ("--demo",))
    try:
        listed = {s["name"]: s["id"] for s in rest(server, "/v1/sims")["sims"]}
        case1, case2 = listed["paper-case-1"], listed["paper-case-2"]
        # A replay to link to: two seconds of paper case 2, replayed in a loop.
        rec = post(server, f"/v1/sims/{case2}/recording/start")["recording"]
        time.sleep(2.0)
        post(server, f"/v1/sims/{case2}/recording/stop")
        replay = post(server, "/v1/replays", {"recording": rec, "loop": True})["id"]

        browser.get(f"{server.http}/#watch={case1},{replay},nobody-7")
        until("the linked simulation drawn", lambda: drawn(browser, case1))
        until("the linked replay drawn", lambda: drawn(browser, replay))
        missing = browser.find_element(By.CSS_SELECTOR, 'article[data-sim="nobody-7"] .status')
        until("the unknown id shown as not found", lambda: missing.text == "not found")
        # Only what the link names is watched, and its boxes are ticked.
        views = {a.get_attribute("data-sim") for a in browser.find_elements(By.CSS_SELECTOR, "article.view")}
        assert views == {case1, replay, "nobody-7"}, views
        until("the ticked boxes", lambda: browser.find_element(By.CSS_SELECTOR, f'#sims input[data-sim="{case1}"]')
              .is_selected() and browser.find_element(By.CSS_SELECTOR, f'#replays input[data-sim="{replay}"]').is_selected())

        def watched():
            h = browser.execute_script("return location.hash")
            return h.removeprefix("#watch=").split(",") if h.startswith("#watch=") else []

        # The hash follows a tick and an untick.
        click(browser, f'#sims input[data-sim="{case2}"]')
        until("the ticked one in the hash", lambda: case2 in watched())
        assert set(watched()) == {case1, replay, "nobody-7", case2}, watched()
        click(browser, f'#sims input[data-sim="{case1}"]')
        until("the unticked one out of the hash", lambda: case1 not in watched())
        assert not browser.find_elements(By.CSS_SELECTOR, f'article[data-sim="{case1}"]')
        # A new hash (another link followed, or the address edited) is followed.
        browser.execute_script("location.hash = arguments[0]", f"#watch={case1}")
        until("the new hash's simulation drawn", lambda: drawn(browser, case1))
        until("only it watched", lambda: {a.get_attribute("data-sim") for a in browser.find_elements(
            By.CSS_SELECTOR, "article.view")} == {case1})
        assert watched() == [case1]
        # Unticking the last one leaves a plain address.
        click(browser, f'#sims input[data-sim="{case1}"]')
        until("no hash", lambda: browser.execute_script("return location.hash") == "")

        severe = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not severe, severe
    finally:
        server.stop(15)
