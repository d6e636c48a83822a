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
        yield driver, f"http://127.0.0.1:{server.server_address[1]}/", episode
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

    driver, url, episode = env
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
