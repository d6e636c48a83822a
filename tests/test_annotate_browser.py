"""End to end in headless Debian Chromium: load the page, press keys, click a trajectory, and
check the answers the server saved on disk."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from halo_jax.annotate.browser import find_chromium, headless_chromium

_browser, _driver = find_chromium()
pytestmark = pytest.mark.skipif(
    _browser is None or _driver is None,
    reason="no chromium/chromedriver binary (make test installs Debian's chromium and chromium-driver)")

T = 8


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from halo_jax.annotate.demo import synthetic_episode
    from halo_jax.annotate.server import make_server

    root = tmp_path_factory.mktemp("browser")
    episode = synthetic_episode(root / "episode", num_frames=T, image_hw=(180, 320))
    server = make_server(episode, port=0)
    th = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    driver = headless_chromium(root / "profile", window=(1300, 800))
    driver.set_page_load_timeout(60)
    try:
        yield driver, f"http://127.0.0.1:{server.server_address[1]}/", episode, server
    finally:
        driver.quit()
        server.shutdown()
        server.server_close()
        server.session.close()


def _wait(driver, script, timeout=30.0):
    end = time.time() + timeout
    while time.time() < end:
        val = driver.execute_script(script)
        if val:
            return val
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for: {script}")


def _settled(driver):
    """Wait until the page's request queue is empty (every keypress saved and rendered)."""
    _wait(driver, "return window.haloAnnotate && window.haloAnnotate.busy === 0 && document.body.dataset.ready === '1'")


def _keys(driver, *keys):
    from selenium.webdriver.common.action_chains import ActionChains
    for k in keys:
        ActionChains(driver).send_keys(k).perform()
        _settled(driver)


def _shown(driver):
    return driver.execute_script(
        "const a = window.haloAnnotate; return {frame: a.frame, answers: a.current.answers, "
        "corrective: a.current.corrective, "
        "yes: [...document.querySelectorAll('#questions li.yes')].map(li => li.dataset.q), "
        "text: document.getElementById('frame-no').textContent};")


def _pick_point(driver):
    """A trajectory and a point on it far from every other trajectory, in viewport pixels."""
    data = driver.execute_script("return window.haloAnnotate.data")
    trajs = data["trajectories"]
    h, w = driver.execute_script("return window.haloAnnotate.imageHW")

    def dist(p, runs):
        best = math.inf
        for run in runs:
            for a, b in zip(run[:-1], run[1:]):
                a, b = np.array(a), np.array(b)
                t = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-9), 0, 1)
                best = min(best, float(np.linalg.norm(a + t * (b - a) - p)))
        return best

    best = (-1.0, None, None)
    for k, runs in enumerate(trajs):
        if k == data["reference_index"]:
            continue
        for run in runs:
            for p in run:
                p = np.array(p)
                if not (5 < p[0] < w - 5 and 5 < p[1] < h - 5):
                    continue
                sep = min(dist(p, trajs[j]) for j in range(len(trajs)) if j != k)
                if sep > best[0]:
                    best = (sep, k, p)
    sep, k, p = best
    assert k is not None and sep > 2.0, "no well-separated trajectory point to click"
    xy = driver.execute_script(
        "const svg = document.getElementById('overlay'); const pt = svg.createSVGPoint();"
        "pt.x = arguments[0]; pt.y = arguments[1]; const s = pt.matrixTransform(svg.getScreenCTM());"
        "return [s.x, s.y];", float(p[0]), float(p[1]))
    return k, xy, data["grid"][k]


def _click_at(driver, x, y):
    from selenium.webdriver.common.actions.action_builder import ActionBuilder
    ab = ActionBuilder(driver)
    ab.pointer_action.move_to_location(int(round(x)), int(round(y)))
    ab.pointer_action.click()
    ab.perform()


def test_keys_click_and_saved_answers(env, tmp_path):
    from selenium.webdriver.common.keys import Keys
    from halo_jax.data.answers import read_answers

    driver, url, episode, _ = env
    driver.get(url)
    _settled(driver)
    assert "halo-jax annotate" in driver.title
    s = _shown(driver)
    assert s["frame"] == 0 and s["text"] == "0" and s["yes"] == []
    # 25 trajectories drawn over the image; the reference highlighted.
    assert driver.execute_script("return new Set([...document.querySelectorAll('#overlay polyline[data-index]')]"
                                 ".map(e => e.dataset.index)).size") == 25
    assert driver.execute_script("return document.querySelectorAll('#overlay polyline.ref').length") >= 1
    assert driver.execute_script("return document.getElementById('frame-img').naturalWidth") == 320

    # L and D toggle, saved at once.
    _keys(driver, "l", "d")
    a = read_answers(episode)
    assert a.answered.tolist() == [True] + [False] * (T - 1)
    assert a.answers[0].tolist() == [True, False, True, False, False]
    assert _shown(driver)["yes"] == ["left", "decelerate"]

    # Space advances; frame 1 shows the carried answers but is not answered until advanced.
    _keys(driver, " ")
    s = _shown(driver)
    assert s["frame"] == 1 and s["yes"] == ["left", "decelerate"]
    assert read_answers(episode).answered.tolist()[:2] == [True, False]
    _keys(driver, Keys.ARROW_RIGHT)
    a = read_answers(episode)
    assert a.answered.tolist()[:3] == [True, True, False]
    assert a.answers[1].tolist() == [True, False, True, False, False]
    assert _shown(driver)["frame"] == 2

    # Clicking before danger is set does nothing but say so.
    k, (x, y), action = _pick_point(driver)
    _click_at(driver, x, y)
    _settled(driver)
    assert "danger" in driver.find_element("id", "message").text.lower()
    assert not read_answers(episode).answered[2]

    # A (accelerate) and X (danger) then a click picks the corrective action.
    _keys(driver, "a", "x")
    a = read_answers(episode)
    assert a.answers[2].tolist() == [True, False, True, True, True] and np.isnan(a.corrective[2]).all()
    _click_at(driver, x, y)
    _settled(driver)
    a = read_answers(episode)
    np.testing.assert_allclose(a.corrective[2], action, atol=1e-4)
    assert driver.execute_script("return document.querySelectorAll('#overlay polyline.corr').length") >= 1
    assert _shown(driver)["corrective"] == pytest.approx(action, abs=1e-4)

    # S moves the corrective action one speed step down the grid (unless already at the bottom row).
    grid = driver.execute_script("return window.haloAnnotate.data.grid")
    _keys(driver, "s")
    expect = grid[k - 5] if k >= 5 else grid[k]
    np.testing.assert_allclose(read_answers(episode).corrective[2], expect, atol=1e-4)

    # G jumps, U goes to the next unanswered frame, Left goes back.
    _keys(driver, "g")
    box = driver.find_element("id", "jump-input")
    box.send_keys(Keys.BACKSPACE * 3 + "6" + Keys.ENTER)
    _settled(driver)
    assert _shown(driver)["frame"] == 6
    _keys(driver, "u")
    assert _shown(driver)["frame"] == 7
    _keys(driver, Keys.ARROW_LEFT)
    assert _shown(driver)["frame"] == 6
    # Nothing was saved by navigating.
    assert read_answers(episode).answered.tolist() == [True, True, True] + [False] * (T - 3)

    # Going back to an answered frame shows its own answers.
    _keys(driver, "g")
    driver.find_element("id", "jump-input").send_keys(Keys.BACKSPACE * 3 + "2" + Keys.ENTER)
    _settled(driver)
    assert _shown(driver)["yes"] == ["left", "decelerate", "accelerate", "danger"]

    # Reopening the page resumes at the first unanswered frame, with the previous answers carried.
    driver.get(url)
    _settled(driver)
    s = _shown(driver)
    assert s["frame"] == 3 and s["yes"] == ["left", "decelerate", "accelerate", "danger"]
    progress = driver.find_element("id", "progress-text").text
    assert progress == f"3 / {T} answered"
    _keys(driver, "x")
    a = read_answers(episode)
    assert a.answers[3].tolist() == [True, False, True, True, False] and np.isnan(a.corrective[3]).all()
    driver.save_screenshot(str(tmp_path / "page.png"))
    assert (tmp_path / "page.png").stat().st_size > 10_000


ATTACK_PAGE = """<!doctype html><html><head><title>attacker</title></head><body>
<iframe name="sink" id="sink"></iframe>
<form id="f" method="POST" action="TARGET/api/answer" enctype="text/plain" target="sink">
<input name='{"frame": FRAME, "answers": null, "x": "' value='"}'></form>
<script>
const T = "TARGET";
const body = JSON.stringify({frame: FRAME, answers: {left: true, right: true, decelerate: true,
                             accelerate: true, danger: true}, corrective: null});
const tries = [
  // The write that went through before: a no-cors POST of a Blob (no Content-Type at all).
  () => fetch(T + "/api/answer", {mode: "no-cors", method: "POST", body: new Blob([body])}),
  () => fetch(T + "/api/answer", {mode: "no-cors", method: "POST",
                                  body: new Blob([body], {type: "application/json"})}),
  () => fetch(T + "/api/advance", {mode: "no-cors", method: "POST",
                                   headers: {"Content-Type": "text/plain"}, body: body}),
  // A CORS write (preflighted) and a CORS read: no CORS headers, so the browser refuses.
  () => fetch(T + "/api/answer", {method: "POST", headers: {"Content-Type": "application/json"}, body: body}),
  () => fetch(T + "/api/answers").then((r) => r.text()),
];
(async () => {
  const out = [];
  for (const t of tries) {
    try {
      const r = await t();
      out.push(typeof r === "string" ? "read" : "sent:" + r.type);
    } catch (e) { out.push("refused"); }
  }
  // Last, a plain form POST into a hidden frame (a navigation, not a fetch).
  document.getElementById("sink").onload = () => { window.attack = out; document.title = "done"; };
  document.getElementById("f").submit();
  setTimeout(() => { window.attack = out; document.title = "done"; }, 3000);
})();
</script></body></html>"""


def test_cross_origin_page_cannot_write(env):
    """A page from another local port tries every write a page can make without reading ours:
    the answers on disk stay byte-for-byte the same, and our own page still saves."""
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
    from selenium.webdriver.common.keys import Keys

    from halo_jax.data.answers import read_answers

    driver, url, episode, server = env
    frame = 5
    page = ATTACK_PAGE.replace("TARGET", url.rstrip("/")).replace("FRAME", str(frame)).encode()

    class Evil(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(page)))
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *a):
            pass

    evil = ThreadingHTTPServer(("127.0.0.1", 0), Evil)
    th = threading.Thread(target=evil.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()

    def files():
        return {p.name: p.read_bytes() for p in episode.iterdir() if p.name.startswith("answers.")
                and p.name != "answers.lock"}

    try:
        server.session.store.flush()  # an earlier test's last answer may still be only in the log
        before = files()
        driver.get(f"http://127.0.0.1:{evil.server_address[1]}/")
        _wait(driver, "return document.title === 'done'")
        results = driver.execute_script("return window.attack")
        time.sleep(0.5)  # let any write that got through reach the disk
        # Nothing changed on disk, and not because the browser never sent the writes: the
        # three no-cors POSTs and the form reached the server and were refused there (the
        # preflighted CORS write and the CORS read the browser stops itself).
        assert files() == before
        assert len(results) == 5, results
        writes = [r for r in server.refused if r[0] == "POST"]
        assert len(writes) >= 4 and {r[2] for r in writes} == {403}, list(server.refused)
        assert all("Origin" in r[3] for r in writes), writes
        assert not read_answers(episode, num_frames=T).answered[frame]
    finally:
        evil.shutdown()
        evil.server_close()

    # The same-origin page still saves.
    driver.get(url)
    _settled(driver)
    _keys(driver, "g")
    driver.find_element("id", "jump-input").send_keys(Keys.BACKSPACE * 3 + str(frame) + Keys.ENTER)
    _settled(driver)
    assert _shown(driver)["frame"] == frame
    was = bool(read_answers(episode, num_frames=T).answers[frame, 1])
    _keys(driver, "r")
    a = read_answers(episode, num_frames=T)
    assert a.answered[frame] and bool(a.answers[frame, 1]) != was
