"""The annotation server's HTTP API, over a real socket: answers, reuse, corrective actions,
resume after a restart (and after SIGKILL), concurrent writers, bad requests, the CLI."""

from __future__ import annotations

import http.client
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from halo_jax.annotate.demo import synthetic_episode
from halo_jax.annotate.server import AnnotationSession, make_server
from halo_jax.data.answers import ANSWERS_FILE, LOG_FILE, QUESTIONS, read_answers
from halo_jax.data.episode import read_episode

T = 12
YES = {q: True for q in QUESTIONS[:4]} | {"danger": False}


@pytest.fixture(scope="module")
def episode_template(tmp_path_factory):
    return synthetic_episode(tmp_path_factory.mktemp("ep") / "episode", num_frames=T, image_hw=(90, 160))


@pytest.fixture(scope="module")
def session_template(episode_template):
    # Built once (jit compile) and re-pointed at a fresh copy of the episode per test.
    return AnnotationSession(episode_template)


@pytest.fixture
def episode(tmp_path, episode_template):
    import shutil
    dst = tmp_path / "episode"
    shutil.copytree(episode_template, dst)
    return dst


class Client:
    """A same-origin client: reads the token from the page, as the page's script does."""

    def __init__(self, server):
        self.host, self.port = server.server_address[:2]
        self.token = None
        status, html = self.request("GET", "/")
        assert status == 200, html
        self.token = re.search(rb'name="halo-annotate-token" content="([^"]+)"', html).group(1).decode()

    def request(self, method, path, body=None, headers=None, raw=None):
        conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        hdrs = {"Content-Type": "application/json"} if data is not None else {}
        if self.token is not None and method == "POST":
            hdrs["X-Halo-Token"] = self.token
        hdrs.update(headers or {})
        conn.request(method, path, body=data, headers=hdrs)
        res = conn.getresponse()
        payload = res.read()
        ctype = res.getheader("Content-Type", "")
        conn.close()
        if ctype.startswith("application/json"):
            return res.status, json.loads(payload)
        return res.status, payload

    def get(self, path):
        return self.request("GET", path)

    def post(self, path, body=None, **kw):
        return self.request("POST", path, body, **kw)


def _serve(episode, session_template=None):
    session = None
    if session_template is not None:
        # Reuse the compiled projector; point the answers at this test's copy.
        import copy
        from halo_jax.data.answers import AnswerStore
        session = copy.copy(session_template)
        session.episode = read_episode(episode)
        session.store = AnswerStore(episode, session.num_frames)
        session._saves = type(session_template._saves)()
    server = make_server(episode, port=0, session=session)
    th = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    return server, th


@pytest.fixture
def served(episode, session_template):
    server, th = _serve(episode, session_template)
    yield Client(server), episode
    server.shutdown()
    server.server_close()
    th.join(timeout=5)


def _project_by_hand(camera, x, y):
    """Independent pinhole projection of ground point (x, y) (robot frame) to pixels."""
    p, h, x0 = camera.pitch_rad, camera.height_m, camera.x_m
    d = np.array([x - x0, y, -h])
    right, down = np.array([0.0, -1, 0]), np.array([-math.sin(p), 0, -math.cos(p)])
    fwd = np.array([math.cos(p), 0, -math.sin(p)])
    xc, yc, zc = right @ d, down @ d, fwd @ d
    return camera.fx * xc / zc + camera.cx, camera.fy * yc / zc + camera.cy


def test_state_page_and_static(served):
    client, episode = served
    status, st = client.get("/api/state")
    assert status == 200
    assert st["num_frames"] == T and st["image_hw"] == [90, 160] and st["camera"] == "jackal"
    assert st["questions"] == list(QUESTIONS)
    assert st["progress"] == {"answered": 0, "total": T, "first_unanswered": 0, "frames_per_minute": 0.0}
    status, html = client.get("/")
    assert status == 200 and b"/static/app.js" in html and b"/static/app.css" in html
    for path in ("/static/app.js", "/static/app.css"):
        status, body = client.get(path)
        assert status == 200 and len(body) > 500
    # Nothing is loaded from the internet: every src/href is a local absolute path.
    refs = re.findall(rb'(?:src|href)="([^"]+)"', html)
    assert refs and all(r.startswith(b"/") for r in refs)
    status, jpeg = client.get("/api/image/3")
    assert status == 200 and jpeg == read_episode(episode).jpeg(3)


def test_frame_grid_and_projection(served, session_template):
    client, episode = served
    ep = read_episode(episode)
    status, f = client.get("/api/frame/5")
    assert status == 200 and f["frame"] == 5 and not f["answered"]
    assert f["recorded"] == pytest.approx([ep.v[5], ep.omega[5]])
    assert len(f["grid"]) == 25 and f["reference_index"] == 12
    assert f["grid"][12] == pytest.approx([ep.v[5], ep.omega[5]], abs=1e-4)
    # Row-major, v outer: the v of row r is reference + (r - 2) * 0.3 (clipped at 0).
    assert f["grid"][7][0] == pytest.approx(max(ep.v[5] - 0.3, 0.0), abs=1e-4)
    assert f["grid"][13][1] == pytest.approx(ep.omega[5] + 0.24, abs=1e-4)
    assert len(f["trajectories"]) == 25 and all(f["trajectories"][k] for k in range(25))
    # The reference's 3-second endpoint, projected by hand (exact unicycle arc).
    v, w = f["grid"][12]
    x, y = v * math.sin(3 * w) / w, v * (1 - math.cos(3 * w)) / w
    u_exp, v_exp = _project_by_hand(session_template.camera, x, y)
    last = f["trajectories"][12][-1][-1]
    assert last == pytest.approx([u_exp, v_exp], abs=0.2)
    # The camera was resized to the frames' size.
    assert session_template.camera.width == 160 and session_template.camera.height == 90
    # Carried corrective drawn on request.
    status, f2 = client.get("/api/frame/5?corrective=0.2,-0.5")
    assert status == 200 and f2["corrective_drawn"] == [0.2, -0.5] and f2["corrective_trajectory"]


def test_answer_saved_at_once(served):
    client, episode = served
    ans = {"left": True, "right": False, "decelerate": True, "accelerate": False, "danger": False}
    status, res = client.post("/api/answer", {"frame": 2, "answers": ans})
    assert status == 200 and res["answered"] and res["answers"] == ans and res["corrective"] is None
    assert res["progress"]["answered"] == 1 and res["progress"]["first_unanswered"] == 0
    a = read_answers(episode)  # on disk already
    assert a.answered.tolist() == [i == 2 for i in range(T)]
    assert a.answers[2].tolist() == [True, False, True, False, False]
    # The list form and un-answering.
    status, res = client.post("/api/answer", {"frame": 2, "answers": None})
    assert status == 200 and not res["answered"]
    assert not read_answers(episode).answered.any()
    status, res = client.post("/api/answer", {"frame": 3, "answers": [False, True, False, True, False]})
    assert status == 200 and res["answers"]["right"] and res["answers"]["accelerate"]
    status, full = client.get("/api/answers")
    assert status == 200 and full["version"] == 1 and [r["frame"] for r in full["frames"]] == [3]


def test_advance_with_reuse(served):
    client, episode = served
    ans = dict(YES, left=False)
    status, res = client.post("/api/advance", {"frame": 0, "answers": ans})
    assert status == 200 and res["saved"]["frame"] == 0
    nxt = res["next"]
    assert nxt["frame"] == 1 and not nxt["answered"]
    assert nxt["shown"] == {"answers": ans, "corrective": None}  # carried, not yet saved
    assert read_answers(episode).answered.tolist()[:2] == [True, False]
    # Advancing again with the carried answers saves frame 1 with them.
    status, res = client.post("/api/advance", {"frame": 1, "answers": nxt["shown"]["answers"]})
    a = read_answers(episode)
    assert a.answered[:2].all() and (a.answers[0] == a.answers[1]).all()
    # An already-answered next frame shows its own answers, not the carried ones.
    other = dict(YES, accelerate=False)
    client.post("/api/answer", {"frame": 3, "answers": other})
    status, res = client.post("/api/advance", {"frame": 2, "answers": ans})
    assert res["next"]["frame"] == 3 and res["next"]["shown"]["answers"] == other
    # At the last frame the next frame is that frame.
    status, res = client.post("/api/advance", {"frame": T - 1, "answers": ans})
    assert status == 200 and res["at_end"] and res["next"]["frame"] == T - 1


def test_corrective_action(served):
    client, episode = served
    status, f = client.get("/api/frame/4")
    pick = f["grid"][3]
    danger = dict(YES, danger=True)
    status, res = client.post("/api/answer", {"frame": 4, "answers": danger, "corrective": pick})
    assert status == 200 and res["corrective"] == pytest.approx(pick)
    a = read_answers(episode)
    np.testing.assert_allclose(a.corrective[4], pick, rtol=1e-6)
    assert a.answers[4, 4]
    status, f = client.get("/api/frame/4")
    assert f["corrective"] == pytest.approx(pick) and f["corrective_trajectory"]
    # Advancing carries danger and its corrective action to the next frame.
    status, res = client.post("/api/advance", {"frame": 4, "answers": danger, "corrective": pick})
    assert res["next"]["shown"]["corrective"] == pytest.approx(pick)
    assert res["next"]["corrective_drawn"] == pytest.approx(pick)
    # Clearing danger clears the corrective action.
    status, res = client.post("/api/answer", {"frame": 4, "answers": YES, "corrective": None})
    assert status == 200 and res["corrective"] is None
    assert np.isnan(read_answers(episode).corrective[4]).all()
    # A corrective action without danger is refused.
    status, err = client.post("/api/answer", {"frame": 4, "answers": YES, "corrective": pick})
    assert status == 400 and "corrective" in err["error"] and "danger" in err["error"]


def test_resume_after_restart(episode, session_template):
    server, th = _serve(episode, session_template)
    c = Client(server)
    for i in range(5):
        c.post("/api/advance", {"frame": i, "answers": YES})
    server.shutdown()
    server.server_close()
    th.join(timeout=5)
    # A fresh session (new store, new process state) resumes at the first unanswered frame.
    server, th = _serve(episode, session_template)
    try:
        status, st = Client(server).get("/api/state")
        assert st["progress"]["answered"] == 5 and st["progress"]["first_unanswered"] == 5
        status, f = Client(server).get("/api/frame/4")
        assert f["answered"] and f["answers"] == YES
    finally:
        server.shutdown()
        server.server_close()


def test_concurrent_writers(served):
    """Two 'tabs' worth of threads hammering the server: every change lands, nothing corrupts."""
    client, episode = served
    errors = []

    def tab(k):
        try:
            for rep in range(3):
                for i in range(k, T, 4):
                    ans = dict(YES, left=bool((i + rep) % 2))
                    status, _ = client.post("/api/answer", {"frame": i, "answers": ans})
                    assert status == 200
                # Both tabs also write the same frame.
                status, _ = client.post("/api/answer", {"frame": 0, "answers": dict(YES, right=bool(k % 2))})
                assert status == 200
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=tab, args=(k,)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    a = read_answers(episode)
    assert a.answered.all()
    for i in range(1, T):
        assert a.answers[i, 0] == bool((i + 2) % 2)  # the last rep wins per frame
    lines = (episode / LOG_FILE).read_text().splitlines()
    n_expected = 3 * (T + 4)
    assert [json.loads(l)["seq"] for l in lines] == list(range(1, n_expected + 1))
    obj = json.loads((episode / ANSWERS_FILE).read_text())
    assert obj["log_seq"] == n_expected


@pytest.mark.parametrize("method, path, body, raw, headers, status, match", [
    ("POST", "/api/answer", None, b"{oops", None, 400, "body: invalid JSON"),
    ("POST", "/api/answer", [1, 2], None, None, 400, "body: expected a JSON object"),
    ("POST", "/api/answer", {"answers": None}, None, None, 400, "frame: missing"),
    ("POST", "/api/answer", {"frame": "3", "answers": None}, None, None, 400, "frame: expected an integer"),
    ("POST", "/api/answer", {"frame": 99, "answers": None}, None, None, 404, r"frame: 99 out of range \[0, 12\)"),
    ("POST", "/api/answer", {"frame": 1}, None, None, 400, "answers: missing"),
    ("POST", "/api/answer", {"frame": 1, "answers": dict(YES, left="yes")}, None, None, 400,
     "answers.left: expected true or false"),
    ("POST", "/api/answer", {"frame": 1, "answers": {"left": True}}, None, None, 400, "missing right"),
    ("POST", "/api/answer", {"frame": 1, "answers": [True] * 4}, None, None, 400, "expected 5 booleans"),
    ("POST", "/api/answer", {"frame": 1, "answers": dict(YES, danger=True), "corrective": [1, "x"]},
     None, None, 400, "corrective: expected null or"),
    ("POST", "/api/answer", {"frame": 1, "answers": None, "extra": 1}, None, None, 400, "unknown field"),
    ("POST", "/api/answer", None, b'{"frame": 1}', {"Content-Type": "text/plain"}, 415, "Content-Type"),
    ("POST", "/api/answer", None, b"x" * (70 * 1024), None, 413, "exceeds the limit"),
    ("POST", "/api/advance", {"frame": -1, "answers": None}, None, None, 404, "frame: -1 out of range"),
    ("GET", "/api/answer", None, None, None, 405, "use POST"),
    ("POST", "/api/state", {}, None, None, 405, "not allowed"),
    ("PUT", "/api/answer", {}, None, None, 405, "not allowed"),
    ("GET", "/api/frame/abc", None, None, None, 400, "frame: expected an integer"),
    ("GET", "/api/frame/12", None, None, None, 404, "out of range"),
    ("GET", "/api/image/-3", None, None, None, 404, "out of range"),
    ("GET", "/api/frame/1?corrective=1", None, None, None, 400, "corrective: expected 'v,omega'"),
    ("GET", "/api/next_unanswered?after=x", None, None, None, 400, "after: expected an integer"),
    ("GET", "/nothing/here", None, None, None, 404, "no such resource"),
])
def test_bad_requests(served, method, path, body, raw, headers, status, match):
    client, episode = served
    got, payload = client.request(method, path, body, headers=headers, raw=raw)
    assert got == status
    assert isinstance(payload, dict) and re.search(match, payload["error"]), payload
    assert "\n" not in payload["error"]
    assert not (episode / LOG_FILE).exists()  # nothing written


_GOOD = {"frame": 1, "answers": YES}
_DANGER = dict(YES, danger=True)


@pytest.mark.parametrize("method, path, body, raw, headers, status, match", [
    # DNS rebinding: the browser reaches our port under the attacker's host name.
    ("GET", "/api/answers", None, None, {"Host": "evil.example:{port}"}, 421, "Host: 'evil.example"),
    ("GET", "/", None, None, {"Host": "evil.example:{port}"}, 421, "is not this server"),
    ("POST", "/api/answer", _GOOD, None, {"Host": "evil.example:{port}"}, 421, "Host"),
    ("GET", "/api/state", None, None, {"Host": "127.0.0.1:1"}, 421, "Host: '127.0.0.1:1'"),
    ("GET", "/api/state", None, None, {"Host": "127.0.0.1.evil.example:{port}"}, 421, "Host"),
    # Another origin (a page on another port, a sandboxed frame, a cross-site fetch).
    ("POST", "/api/answer", _GOOD, None, {"Origin": "http://127.0.0.1:1"}, 403, "Origin: 'http://127.0.0.1:1'"),
    ("POST", "/api/answer", _GOOD, None, {"Origin": "null"}, 403, "Origin: 'null'"),
    ("POST", "/api/answer", _GOOD, None, {"Origin": "http://localhost:{port}"}, 403, "Origin"),
    ("GET", "/api/answers", None, None, {"Origin": "http://evil.example"}, 403, "Origin"),
    ("POST", "/api/answer", _GOOD, None, {"Sec-Fetch-Site": "cross-site"}, 403, "Sec-Fetch-Site"),
    ("POST", "/api/answer", _GOOD, None, {"Sec-Fetch-Site": "same-site"}, 403, "Sec-Fetch-Site"),
    # Not JSON, or no token.
    ("POST", "/api/answer", None, b'{"frame": 1, "answers": null}', {"Content-Type": ""}, 415,
     r"Content-Type: expected application/json, got \(none\)"),
    ("POST", "/api/answer", None, b'{"frame": 1, "answers": null}',
     {"Content-Type": "application/x-www-form-urlencoded"}, 415, "Content-Type"),
    ("POST", "/api/answer", _GOOD, None, {"X-Halo-Token": ""}, 403, "X-Halo-Token: missing token"),
    ("POST", "/api/advance", _GOOD, None, {"X-Halo-Token": "guess"}, 403, "X-Halo-Token: wrong token"),
    ("OPTIONS", "/api/answer", None, None, {"Access-Control-Request-Method": "POST"}, 405, "not allowed"),
    # Hostile bodies: huge integers, deep nesting, NaN, out-of-range actions.
    ("POST", "/api/answer", None, b'{"frame": ' + b"9" * 400 + b', "answers": null}', None, 400,
     "body: invalid JSON: integer of 400 digits"),
    ("POST", "/api/answer", None, b'{"frame": 1, "answers": ' + json.dumps(_DANGER).encode()
     + b', "corrective": [' + b"1" * 400 + b', 0]}', None, 400, "integer of 400 digits"),
    ("POST", "/api/answer", None, b"[" * 30000 + b"]" * 30000, None, 400, "body: JSON nested too deeply"),
    ("POST", "/api/answer", None, b'{"frame": 1, "answers": ' + b'{"a": ' * 5000 + b"1" + b"}" * 5000
     + b"}", None, 400, "nested too deeply"),
    ("POST", "/api/answer", None, b'{"frame": 1, "answers": ' + json.dumps(_DANGER).encode()
     + b', "corrective": [NaN, 0]}', None, 400, "NaN is not a number JSON allows"),
    ("POST", "/api/answer", {"frame": 1, "answers": _DANGER, "corrective": [50, 9]}, None, None, 400,
     r"corrective: v 50 m/s outside the grid's limits \[0, 2\]"),
    ("POST", "/api/answer", {"frame": 1, "answers": _DANGER, "corrective": [0.3, -1.6]}, None, None, 400,
     r"omega -1.6 rad/s outside the grid's limits \[-1.5, 1.5\]"),
    ("POST", "/api/advance", {"frame": 1, "answers": _DANGER, "corrective": [-0.3, 0]}, None, None, 400,
     "v -0.3 m/s outside"),
    ("POST", "/api/answer", {"frame": 1, "answers": _DANGER, "corrective": [1e308, 0]}, None, None, 400,
     "outside the grid's limits"),
    ("POST", "/api/answer", None, b'{"frame": 1, "answers": ' + json.dumps(_DANGER).encode()
     + b', "corrective": [1e400, 0]}', None, 400, "corrective: expected finite numbers"),
    ("POST", "/api/answer", None, b"\xff\xfe{}", None, 400, "body: not UTF-8"),
])
def test_foreign_and_hostile_requests_refused(served, method, path, body, raw, headers, status, match):
    """Each refusal alone (everything else about the request is right): the status, a one-line
    JSON error naming the header or field, nothing written, and the server keeps serving."""
    client, episode = served
    headers = {k: v.replace("{port}", str(client.port)) for k, v in headers.items()} if headers else None
    got, payload = client.request(method, path, body, headers=headers, raw=raw)
    assert got == status, payload
    assert isinstance(payload, dict) and re.search(match, payload["error"]), payload
    assert "\n" not in payload["error"] and len(payload["error"]) < 300
    assert not (episode / LOG_FILE).exists() and not (episode / ANSWERS_FILE).exists()
    # Still serving, and the same request done right is accepted.
    assert client.get("/api/state")[0] == 200
    assert client.post("/api/answer", _GOOD)[0] == 200


def test_same_origin_and_loopback_names_accepted(served):
    client, episode = served
    for host in (f"localhost:{client.port}", f"LOCALHOST:{client.port}", f"[::1]:{client.port}"):
        assert client.request("GET", "/api/state", headers={"Host": host})[0] == 200
    origin = {"Origin": f"http://127.0.0.1:{client.port}", "Sec-Fetch-Site": "same-origin"}
    status, res = client.post("/api/answer", _GOOD, headers=origin)
    assert status == 200 and res["answered"]
    status, res = client.post("/api/answer", {"frame": 2, "answers": _DANGER, "corrective": [2.0, -1.5]})
    assert status == 200 and res["corrective"] == [2.0, -1.5]  # the limits themselves are allowed
    assert read_answers(episode).answered.nonzero()[0].tolist() == [1, 2]


def test_missing_host_refused(served):
    """An HTTP/1.0 request without Host (http.client always sends one): a raw socket."""
    import socket
    client, _ = served
    with socket.create_connection((client.host, client.port), timeout=10) as sock:
        sock.sendall(b"GET /api/answers HTTP/1.0\r\n\r\n")
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    head, _, payload = data.partition(b"\r\n\r\n")
    assert head.split(b" ")[1] == b"421" and b"(missing)" in payload


def test_allowed_hosts():
    from halo_jax.annotate.server import allowed_hosts
    assert allowed_hosts("127.0.0.1", 8765) == {"127.0.0.1:8765", "localhost:8765", "[::1]:8765"}
    assert "192.168.1.5:81" in allowed_hosts("192.168.1.5", 81)
    assert allowed_hosts("0.0.0.0", 81) == allowed_hosts("127.0.0.1", 81)
    assert "[fe80::1]:9" in allowed_hosts("fe80::1", 9)
    assert "localhost" in allowed_hosts("127.0.0.1", 80) and "localhost" not in allowed_hosts("127.0.0.1", 81)


def test_second_session_on_an_episode_is_refused(episode):
    """One annotation server per episode: the second is refused (InputError, one line) until the
    first closes; a killed holder would release the lock with its process."""
    from halo_jax.errors import InputError
    first = AnnotationSession(episode)
    try:
        with pytest.raises(InputError, match=r"annotate\.lock: the episode is already being annotated"):
            AnnotationSession(episode)
    finally:
        first.close()
    AnnotationSession(episode).close()


def test_next_unanswered_wraps(served):
    client, _ = served
    for i in (0, 1, 2, 5):
        client.post("/api/answer", {"frame": i, "answers": YES})
    assert client.get("/api/next_unanswered?after=0")[1] == {"frame": 3}
    assert client.get("/api/next_unanswered?after=4")[1] == {"frame": 6}
    for i in range(6, T):
        client.post("/api/answer", {"frame": i, "answers": YES})
    assert client.get("/api/next_unanswered?after=8")[1] == {"frame": 3}
    for i in (3, 4):
        client.post("/api/answer", {"frame": i, "answers": YES})
    assert client.get("/api/next_unanswered?after=8")[1] == {"frame": None}
    status, st = client.get("/api/state")
    assert st["progress"]["answered"] == T and st["progress"]["first_unanswered"] is None
    assert st["progress"]["frames_per_minute"] > 0


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "halo_jax.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=120, **kw)


def test_cli_server_survives_sigkill(episode):
    """The real command: answers posted to it are on disk even after it is killed with SIGKILL."""
    proc = subprocess.Popen([sys.executable, "-m", "halo_jax.cli", "annotate", str(episode), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = None
        deadline = time.time() + 90
        while time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
            if m:
                port = int(m.group(1))
                break
        assert port, proc.stderr.read() if proc.poll() is not None else "no URL printed"

        class _S:
            server_address = ("127.0.0.1", port)
        c = Client(_S)
        for i in range(3):
            assert c.post("/api/advance", {"frame": i, "answers": YES})[0] == 200
        c.post("/api/answer", {"frame": 3, "answers": dict(YES, danger=True), "corrective": [0.3, 0.24]})
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    a = read_answers(episode)
    assert a.answered.tolist() == [True] * 4 + [False] * (T - 4)
    np.testing.assert_allclose(a.corrective[3], [0.3, 0.24], rtol=1e-6)


def test_cli_import_export(episode, tmp_path):
    csv_in = tmp_path / "in.csv"
    csv_in.write_text("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n"
                      "1,1,0,1,0,0,,\n4,0,0,1,0,1,0.25,-0.5\n")
    r = _cli("annotate", episode, "--import", csv_in)
    assert r.returncode == 0, r.stderr
    assert "imported 2 answered frames" in r.stdout
    a = read_answers(episode)
    assert a.answered.nonzero()[0].tolist() == [1, 4]
    np.testing.assert_allclose(a.corrective[4], [0.25, -0.5])
    out_json, out_csv = tmp_path / "out.json", tmp_path / "out.csv"
    r = _cli("annotate", episode, "--export", out_json)
    assert r.returncode == 0, r.stderr
    obj = json.loads(out_json.read_text())
    assert obj["num_frames"] == T and [f["frame"] for f in obj["frames"]] == [1, 4]
    r = _cli("annotate", episode, "--export", out_csv)
    assert out_csv.read_text().splitlines()[1:] == ["1,1,0,1,0,0,,", "4,0,0,1,0,1,0.25,-0.5"]


def test_cli_bad_input(episode, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n"
                   "1,1,0,1,0,0,,\n99,1,1,1,1,1,,\n")
    before = sorted(p.name for p in episode.iterdir())
    r = _cli("annotate", episode, "--import", bad)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "bad.csv: line 3: frame: 99 out of range" in r.stderr
    assert not read_answers(episode, num_frames=T).answered.any()  # nothing half-imported
    assert sorted(p.name for p in episode.iterdir() if p.name != "answers.lock") == \
        [n for n in before if n != "answers.lock"]
    r = _cli("annotate", tmp_path / "missing")
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "missing" in r.stderr
    r = _cli("annotate", episode, "--export", tmp_path / "out.txt")
    assert r.returncode == 2 and "expected .csv or .json" in r.stderr
    r = _cli("annotate", episode, "--port", "70000")
    assert r.returncode == 2 and "--port" in r.stderr


def test_page_limits_are_the_grids():
    """The server's corrective range is the grid the page draws, so every drawn action saves."""
    import inspect

    from halo_jax.annotate.server import PAGE_V_LIM, PAGE_W_LIM
    from halo_jax.nn.reward_model import ActionGridConfig
    from halo_jax.preferences import action_grid

    sig = inspect.signature(action_grid).parameters
    assert PAGE_V_LIM == ActionGridConfig().v_lim == sig["v_lim"].default
    assert PAGE_W_LIM == ActionGridConfig().w_lim == sig["w_lim"].default
