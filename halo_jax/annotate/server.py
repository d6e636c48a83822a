"""The annotation server: a JSON API over one episode's frames and answers, plus the static page.

Endpoints (all JSON unless noted; errors are 4xx with {"error": "<field>: <problem>"}):

  GET  /                         the page (index.html); /static/app.js, /static/app.css
  GET  /api/state                episode name, num_frames, image size, camera, questions, progress
  GET  /api/frame/<i>[?corrective=v,omega]
                                 frame i: stamp, recorded action, its 25-action grid with the
                                 trajectories projected in pixels (reference at index 12), the
                                 stored answers, and the polyline of a corrective action (the
                                 stored one, or the one given in the query, to draw carried answers)
  GET  /api/image/<i>            frame i's JPEG bytes (image/jpeg)
  POST /api/answer               {"frame": i, "answers": {"left": b, ...} or [5 booleans] or null,
                                  "corrective": [v, omega] or null}; saved at once (log + answers.json)
                                 -> {"frame", "answered", "answers", "corrective", "progress"}
  POST /api/advance              the same body: save frame i, then -> {"saved": <as above>,
                                  "next": frame i+1 (as /api/frame) with "shown": the answers to
                                  show there (its own if answered, else the ones just saved),
                                  "at_end": true at the last frame}
  GET  /api/next_unanswered?after=i
                                 {"frame": next unanswered after i (wrapping), or null}
  GET  /api/answers              the whole answers.json object (schema in halo_jax.data.answers)

Who may talk to it. The page has no login, so a page the user opens elsewhere in the same browser
must not be able to write (or read) answers. Every request must name the server in its `Host`
header as a loopback name (127.0.0.1, localhost, [::1], or the literal address it listens on)
with its port: a DNS-rebinding page reaches the port under its own host name and is refused
(421). A request carrying `Origin` (or `Sec-Fetch-Site`) must come from this very origin (403).
A POST must also be `Content-Type: application/json` (415; a cross-origin `no-cors` fetch or
form cannot send that) and carry the per-server token from the page's `<meta
name="halo-annotate-token">` in `X-Halo-Token` (403; another origin cannot read the page). The
body is at most MAX_BODY bytes (413), JSON at most 64 levels deep with integers of at most 20
digits (400), and a corrective action must lie within the grid's limits (400).
"""

from __future__ import annotations

import collections
import hmac
import ipaddress
import json
import math
import re
import secrets
import sys
import threading
import time
from functools import lru_cache
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlparse

import numpy as np

from halo_jax.data.answers import (
    QUESTIONS, AnswerStore, SessionLock, answers_to_json, loads_json, read_answers)
from halo_jax.data.answers.codec import check_corrective
from halo_jax.errors import InputError

__all__ = ["AnnotationSession", "make_server", "RequestError", "allowed_hosts"]

#: Largest request body accepted (bytes; ours: an answer is ~150 bytes).
MAX_BODY = 64 * 1024
#: answers.json is rewritten at most this often while answers arrive, and by a background flush
#: (s; ours). Every answer is in the fsynced log at once regardless.
COMPACT_INTERVAL_S = 1.0
#: Window of the frames-per-minute figure (s; ours).
RATE_WINDOW_S = 300.0
#: A client that sends its request this slowly is cut off (s; ours): one slow client must not
#: hold a handler thread forever.
REQUEST_TIMEOUT_S = 30.0
#: Header that carries the page's token on every POST.
TOKEN_HEADER = "X-Halo-Token"
#: Placeholder in index.html replaced by the server's token.
TOKEN_PLACEHOLDER = b"__HALO_ANNOTATE_TOKEN__"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")
#: A corrective action the page posts must be one its grid can offer: the limits the 25-action
#: grid is clipped to (m/s, rad/s; `halo_jax.preferences.action_grid`'s defaults, ours).
PAGE_V_LIM = (0.0, 2.0)
PAGE_W_LIM = (-1.5, 1.5)
#: How many foreign (403 / 415 / 421) requests `server.refused` remembers (ours).
REFUSED_KEPT = 100

STATIC_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/app.css": ("app.css", "text/css; charset=utf-8"),
}


class RequestError(Exception):
    """A bad request: HTTP status and a one-line message naming the field."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = int(status)
        self.message = message


class AnnotationSession:
    """One episode being annotated: frames, projected trajectories and the crash-safe answers."""

    def __init__(self, episode_dir, *, camera: str | None = None):
        from halo_jax.annotate.trajectories import camera_for_episode, make_projector
        from halo_jax.data.episode import read_episode

        self.episode = read_episode(episode_dir)
        self.num_frames = len(self.episode)
        if self.num_frames == 0:
            raise InputError(f"{episode_dir}: the episode has no frames")
        try:
            self.camera, self.camera_name, self.camera_note = camera_for_episode(
                self.episode.meta, self.episode.image_hw, camera)
        except InputError as err:  # name the file, not just "meta.json"
            raise InputError(f"{self.episode.path}/{err}") from None
        # Damaged answers are refused before any lock file is created in the episode.
        read_answers(self.episode.path, num_frames=self.num_frames)
        # One server per episode: a second one would only confuse the annotator (two pages
        # overwriting each other), so it is refused before anything is written.
        self.lock = SessionLock(self.episode.path).acquire()
        try:
            self.store = AnswerStore(self.episode.path, self.num_frames, compact_interval_s=COMPACT_INTERVAL_S)
        except BaseException:
            self.lock.release()
            raise
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="answers-flush", daemon=True)
        self._flusher.start()
        self._project, self._project_actions = make_projector(self.camera)
        self._grid_cache = lru_cache(maxsize=512)(self._grid_uncached)
        self._rate_lock = threading.Lock()
        self._saves: collections.deque = collections.deque()  # (time, frame) of answers saved here

    def _flush_loop(self) -> None:
        while not self._stop.wait(COMPACT_INTERVAL_S):
            try:
                self.store.flush()
            except Exception:  # noqa: BLE001 - the log already holds every change; retry next tick
                pass

    def close(self) -> None:
        """Stop the background flush, bring answers.json up to date and release the episode."""
        self._stop.set()
        try:
            self.store.flush()
        finally:
            lock = getattr(self, "lock", None)
            if lock is not None:
                lock.release()

    # -- data
    def _grid_uncached(self, i: int) -> dict:
        return self._project((float(self.episode.v[i]), float(self.episode.omega[i])))

    def frame_index(self, raw: str) -> int:
        try:
            i = int(raw)
        except (TypeError, ValueError):
            raise RequestError(400, f"frame: expected an integer, got {raw!r}") from None
        if not 0 <= i < self.num_frames:
            raise RequestError(404, f"frame: {i} out of range [0, {self.num_frames})")
        return i

    def progress(self, answers=None) -> dict:
        answers = answers if answers is not None else self.store.snapshot()
        now = time.time()
        with self._rate_lock:
            while self._saves and now - self._saves[0][0] > RATE_WINDOW_S:
                self._saves.popleft()
            frames = {f for _, f in self._saves}
            if len(self._saves) >= 2:
                span = max(now - self._saves[0][0], 1.0)
                fpm = len(frames) / (span / 60.0)
            else:
                fpm = 0.0
        first = answers.first_unanswered()
        return {"answered": int(answers.answered.sum()), "total": self.num_frames,
                "first_unanswered": first, "frames_per_minute": round(fpm, 1)}

    def state(self) -> dict:
        h, w = self.episode.image_hw
        return {"episode": self.episode.path.name, "path": str(self.episode.path),
                "num_frames": self.num_frames, "image_hw": [h, w], "camera": self.camera_name,
                "camera_note": self.camera_note, "questions": list(QUESTIONS),
                "progress": self.progress()}

    def frame(self, i: int, corrective_query: str | None = None) -> dict:
        answers = self.store.snapshot()
        grid = self._grid_cache(i)
        corr = answers.corrective[i]
        stored_corr = None if np.isnan(corr[0]) else [float(f"{corr[0]:.7g}"), float(f"{corr[1]:.7g}")]
        draw = stored_corr
        if corrective_query:
            draw = _parse_action_query(corrective_query)
        out = {
            "frame": i,
            "stamp": float(self.episode.stamps[i]),
            "recorded": [float(self.episode.v[i]), float(self.episode.omega[i])],
            **grid,
            "answered": bool(answers.answered[i]),
            "answers": {q: bool(a) for q, a in zip(QUESTIONS, answers.answers[i])},
            "corrective": stored_corr,
            "corrective_trajectory": self._project_actions([draw])[0] if draw is not None else None,
            "corrective_drawn": draw,
            "progress": self.progress(answers),
        }
        return out

    def answer(self, body) -> dict:
        if not isinstance(body, dict):
            raise RequestError(400, "body: expected a JSON object")
        unknown = set(body) - {"frame", "answers", "corrective"}
        if unknown:
            raise RequestError(400, f"body: unknown field(s) {', '.join(sorted(unknown))}")
        if "frame" not in body:
            raise RequestError(400, "frame: missing")
        frame = body["frame"]
        if not isinstance(frame, int) or isinstance(frame, bool):
            raise RequestError(400, f"frame: expected an integer, got {json.dumps(frame)[:40]}")
        if not 0 <= frame < self.num_frames:
            raise RequestError(404, f"frame: {frame} out of range [0, {self.num_frames})")
        if "answers" not in body:
            raise RequestError(400, "answers: missing (an object of 5 booleans, a list of 5, or null)")
        raw = body["answers"]
        if raw is None:
            ans = None
        elif isinstance(raw, dict):
            missing = [q for q in QUESTIONS if q not in raw]
            extra = sorted(set(raw) - set(QUESTIONS))
            if missing or extra:
                raise RequestError(400, f"answers: expected exactly the keys {list(QUESTIONS)}"
                                        f"{'; missing ' + ', '.join(missing) if missing else ''}"
                                        f"{'; unknown ' + ', '.join(extra) if extra else ''}")
            ans = [raw[q] for q in QUESTIONS]
        elif isinstance(raw, list):
            if len(raw) != 5:
                raise RequestError(400, f"answers: expected 5 booleans, got {len(raw)}")
            ans = list(raw)
        else:
            raise RequestError(400, "answers: expected an object of 5 booleans, a list of 5, or null")
        if ans is not None:
            for q, a in zip(QUESTIONS, ans):
                if not isinstance(a, bool):
                    raise RequestError(400, f"answers.{q}: expected true or false, got {json.dumps(a)[:40]}")
        corr = body.get("corrective")
        if corr is not None:
            if (not isinstance(corr, list) or len(corr) != 2
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in corr)):
                raise RequestError(400, "corrective: expected null or [v, omega] (two finite numbers)")
            try:
                corr = [float(corr[0]), float(corr[1])]
                check_corrective(corr[0], corr[1], "corrective", v_lim=PAGE_V_LIM, w_lim=PAGE_W_LIM,
                                 limits="the grid's limits")
            except OverflowError:
                raise RequestError(400, "corrective: number out of range") from None
            except InputError as err:
                raise RequestError(400, str(err)) from None
            if ans is None or not ans[4]:
                raise RequestError(400, "corrective: only allowed when danger is true")
        try:
            answers = self.store.set(frame, ans, corr)
        except InputError as err:  # pragma: no cover - validated above; the store re-checks
            raise RequestError(400, str(err)) from None
        if ans is not None:
            with self._rate_lock:
                self._saves.append((time.time(), frame))
        c = answers.corrective[frame]
        return {"frame": frame, "answered": bool(answers.answered[frame]),
                "answers": {q: bool(a) for q, a in zip(QUESTIONS, answers.answers[frame])},
                "corrective": None if np.isnan(c[0]) else [float(f"{c[0]:.7g}"), float(f"{c[1]:.7g}")],
                "progress": self.progress(answers)}

    def advance(self, body) -> dict:
        """Save frame i's answers, then return frame i+1 to show with the answers carried over.

        The paper's reuse of previous responses: an unanswered next frame is shown ("shown") with
        the answers just saved, but is not answered until the annotator changes or advances it;
        an answered next frame shows its own answers. At the last frame "next" is that frame.
        """
        saved = self.answer(body)
        i = saved["frame"]
        nxt = min(i + 1, self.num_frames - 1)
        carry = saved["corrective"] if saved["answers"]["danger"] else None
        data = self.frame(nxt, None if carry is None else f"{carry[0]},{carry[1]}")
        if data["answered"]:
            data["shown"] = {"answers": data["answers"], "corrective": data["corrective"]}
        else:
            data["shown"] = {"answers": saved["answers"], "corrective": carry}
        return {"saved": saved, "next": data, "at_end": nxt == i}

    def next_unanswered(self, after: int) -> int | None:
        answered = self.store.snapshot().answered
        order = np.concatenate([np.arange(after + 1, self.num_frames), np.arange(0, after + 1)])
        todo = order[~answered[order]]
        return int(todo[0]) if todo.size else None

    def answers_json(self) -> dict:
        return answers_to_json(self.store.snapshot())


def _parse_action_query(raw: str):
    parts = raw.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise RequestError(400, f"corrective: expected 'v,omega', got {raw!r}") from None
    if len(vals) != 2 or not all(math.isfinite(x) for x in vals):
        raise RequestError(400, f"corrective: expected 'v,omega' (two finite numbers), got {raw!r}")
    return vals


_FRAME_RE = re.compile(r"^/api/frame/([^/]+)$")
_IMAGE_RE = re.compile(r"^/api/image/([^/]+)$")


def allowed_hosts(bound_host: str, port: int) -> frozenset[str]:
    """The `Host` header values a server listening on (bound_host, port) answers.

    Loopback names with the port, plus the literal address it listens on when that is one
    specific IP (an IP literal cannot be rebound by DNS; 0.0.0.0 and :: are not an address).
    Port 80 may also be left out, as browsers do.
    """
    names = set(LOOPBACK_NAMES)
    try:
        ip = ipaddress.ip_address(bound_host)
    except ValueError:
        ip = None
    if ip is not None and not ip.is_unspecified:
        names.add(f"[{ip.compressed}]" if ip.version == 6 else ip.compressed)
    hosts = {f"{n}:{int(port)}" for n in names}
    if int(port) == 80:
        hosts |= names
    return frozenset(hosts)


def _make_handler(session: AnnotationSession, quiet: bool, token: str):
    static_root = resources.files("halo_jax.annotate") / "static"
    token_bytes = token.encode("ascii")
    refused = collections.deque(maxlen=REFUSED_KEPT)

    class Handler(BaseHTTPRequestHandler):
        server_version = "halo-jax-annotate"
        protocol_version = "HTTP/1.1"
        timeout = REQUEST_TIMEOUT_S

        def log_message(self, fmt, *args):  # noqa: D401 - quiet by default
            if not quiet:
                super().log_message(fmt, *args)

        def _send(self, status: int, body: bytes, ctype: str, cache: str = "no-store"):
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", cache)
            self.send_header("X-Content-Type-Options", "nosniff")
            # No other origin may embed the images or the API's answers (no-cors reads), frame
            # the page (clickjacking) or learn the URL from a Referer.
            self.send_header("Cross-Origin-Resource-Policy", "same-origin")
            self.send_header("Content-Security-Policy", "frame-ancestors 'none'")
            self.send_header("X-Frame-Options", "DENY")
            self.send_header("Referrer-Policy", "no-referrer")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _json(self, status: int, obj) -> None:
            self._send(status, json.dumps(obj).encode("utf-8"), "application/json")

        def _error(self, status: int, message: str) -> None:
            self._json(status, {"error": message})

        def _dispatch(self, fn):
            try:
                self._check_origin()
                fn()
            except RequestError as err:
                if err.status in (403, 415, 421):
                    refused.append((self.command, urlparse(self.path).path, err.status, err.message))
                if self.command not in ("GET", "HEAD"):
                    self.close_connection = True  # its body may be unread: do not parse it as a request
                self._error(err.status, err.message)
            except InputError as err:
                self._error(422, str(err))
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                self.close_connection = True
            except Exception as err:  # noqa: BLE001 - one bad request must not take the server down
                self.close_connection = True
                print(f"annotate: internal error on {self.command} {urlparse(self.path).path}: "
                      f"{type(err).__name__}: {err}", file=sys.stderr)
                try:
                    self._error(500, f"internal error: {type(err).__name__}")
                except OSError:
                    pass

        def _check_origin(self):
            """Host (DNS rebinding), Origin and Sec-Fetch-Site (cross-origin pages): see the module doc."""
            port = self.server.server_address[1]
            host = (self.headers.get("Host") or "").strip().lower()
            if host not in allowed_hosts(self.server.server_address[0], port):
                self.close_connection = True
                raise RequestError(421, f"Host: {host or '(missing)'!r} is not this server; open "
                                        f"http://127.0.0.1:{port}/")
            origin = self.headers.get("Origin")
            if origin is not None and origin.strip().lower() != f"http://{host}":
                raise RequestError(403, f"Origin: {origin!r} is not this page's origin http://{host}")
            site = self.headers.get("Sec-Fetch-Site")
            if site is not None and site.strip().lower() not in ("same-origin", "none"):
                raise RequestError(403, f"Sec-Fetch-Site: {site!r}: only this page may use the API")

        def do_GET(self):
            self._dispatch(self._get)

        do_HEAD = do_GET

        def do_POST(self):
            self._dispatch(self._post)

        def do_PUT(self):
            self._dispatch(self._not_allowed)

        do_DELETE = do_PATCH = do_OPTIONS = do_PUT

        def _not_allowed(self):
            raise RequestError(405, f"method {self.command} not allowed on {urlparse(self.path).path}")

        def _get(self):
            url = urlparse(self.path)
            query = parse_qs(url.query)
            path = url.path
            if path in STATIC_FILES:
                name, ctype = STATIC_FILES[path]
                data = (static_root / name).read_bytes()
                if name == "index.html":
                    data = data.replace(TOKEN_PLACEHOLDER, token_bytes)
                self._send(200, data, ctype)
            elif path == "/api/state":
                self._json(200, session.state())
            elif m := _FRAME_RE.match(path):
                corr = query.get("corrective", [None])[0]
                self._json(200, session.frame(session.frame_index(m.group(1)), corr))
            elif m := _IMAGE_RE.match(path):
                i = session.frame_index(m.group(1))
                self._send(200, session.episode.jpeg(i), "image/jpeg", cache="max-age=3600")
            elif path == "/api/next_unanswered":
                raw = query.get("after", ["-1"])[0]
                try:
                    after = int(raw)
                except ValueError:
                    raise RequestError(400, f"after: expected an integer, got {raw!r}") from None
                after = min(max(after, -1), session.num_frames - 1)
                self._json(200, {"frame": session.next_unanswered(after)})
            elif path == "/api/answers":
                self._json(200, session.answers_json())
            elif path == "/favicon.ico":
                self._send(204, b"", "image/x-icon")
            elif path in ("/api/answer", "/api/advance"):
                raise RequestError(405, f"method GET not allowed on {path} (use POST)")
            else:
                raise RequestError(404, f"path: no such resource {path}")

        def _post(self):
            path = urlparse(self.path).path
            if path not in ("/api/answer", "/api/advance"):
                if (path in STATIC_FILES or path in ("/api/state", "/api/next_unanswered", "/api/answers")
                        or _FRAME_RE.match(path) or _IMAGE_RE.match(path)):
                    raise RequestError(405, f"method POST not allowed on {path}")
                raise RequestError(404, f"path: no such resource {path}")
            length = self.headers.get("Content-Length")
            if length is None:
                raise RequestError(411, "Content-Length: missing")
            try:
                n = int(length)
            except ValueError:
                raise RequestError(400, f"Content-Length: not an integer ({length!r})") from None
            if n < 0 or n > MAX_BODY:
                # Do not read a huge body; close the connection instead.
                self.close_connection = True
                raise RequestError(413, f"body: {n} bytes exceeds the limit of {MAX_BODY}")
            raw = self.rfile.read(n)
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            if ctype != "application/json":
                raise RequestError(415, f"Content-Type: expected application/json, got {ctype or '(none)'}")
            sent = (self.headers.get(TOKEN_HEADER) or "").encode("ascii", "replace")
            if not hmac.compare_digest(sent, token_bytes):
                raise RequestError(403, f"{TOKEN_HEADER}: {'wrong' if sent else 'missing'} token "
                                        "(reload the page served by this server)")
            try:
                body = loads_json(raw, "body")
            except InputError as err:
                raise RequestError(400, str(err)) from None
            self._json(200, session.answer(body) if path == "/api/answer" else session.advance(body))

    Handler.refused = refused
    return Handler


def make_server(episode_dir, *, host: str = "127.0.0.1", port: int = 8765, camera: str | None = None,
                quiet: bool = True, session: AnnotationSession | None = None,
                token: str | None = None) -> ThreadingHTTPServer:
    """Build (not start) the threaded HTTP server for `episode_dir`; port 0 picks a free port.

    `server.session` is the AnnotationSession; `server.token` the token its page sends with
    every POST (random per server unless given); `server.refused` the last REFUSED_KEPT requests
    refused as foreign (method, path, status, message); `server.serve_forever()` serves until
    shutdown().
    """
    own = session is None
    session = session or AnnotationSession(episode_dir, camera=camera)
    token = token or secrets.token_urlsafe(24)
    try:
        server = ThreadingHTTPServer((host, int(port)), _make_handler(session, quiet, token))
    except OSError as err:
        if own:
            session.close()
        raise InputError(f"--port: cannot listen on {host}:{port} ({err.strerror})") from None
    server.daemon_threads = True
    server.session = session
    server.token = token
    server.refused = server.RequestHandlerClass.refused
    return server
