"""Screenshot of the annotation page for the README (docs/img/annotate.png).

    .venv/bin/python data_tools/annotate_screenshot.py [OUT.png]

Builds a synthetic episode, serves it, answers a few frames through the API (one of them with
danger and a corrective action), opens the page in headless Debian Chromium and saves a PNG.
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path


def main(argv=None) -> int:
    from halo_jax.errors import OneLineParser

    ap = OneLineParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="docs/img/annotate.png", help="PNG to write (default: %(default)s)")
    out = ap.parse_args(argv).out

    from halo_jax.annotate.browser import headless_chromium
    from halo_jax.annotate.demo import synthetic_episode
    from halo_jax.annotate.server import make_server

    with tempfile.TemporaryDirectory() as tmp:
        episode = synthetic_episode(Path(tmp) / "episode", num_frames=60, image_hw=(360, 640))
        server = make_server(episode, port=0)
        # Earlier answers written straight to the store (they do not count in frames/minute).
        for i in range(17):
            server.session.store.set(i, [True, False, True, False, False])
        th = threading.Thread(target=server.serve_forever, daemon=True)
        th.start()
        driver = headless_chromium(Path(tmp) / "profile", window=(1320, 980))
        try:
            driver.get(f"http://127.0.0.1:{server.server_address[1]}/")
            wait = "return window.haloAnnotate && window.haloAnnotate.busy === 0 && document.body.dataset.ready === '1'"
            end = time.time() + 30
            while not driver.execute_script(wait) and time.time() < end:
                time.sleep(0.05)
            from selenium.webdriver.common.action_chains import ActionChains
            # Danger, then a corrective action picked with the keys (slower, more to the right).
            for key in ("x", "s", "e"):
                ActionChains(driver).send_keys(key).perform()
                end = time.time() + 10
                while not driver.execute_script(wait) and time.time() < end:
                    time.sleep(0.05)
            time.sleep(0.3)
            Path(out).parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(out))
        finally:
            driver.quit()
            server.shutdown()
            server.server_close()
            server.session.close()
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
