"""`browse RUN`: the run browser served on the loopback interface only (127.0.0.1), by the standard library's
threading HTTP server.

What it answers (GET only; anything else is 404 or 405):

    /                        the page (orchestrator.browse.page)
    /api/index               the run's head (id, status, …) and the compact index of every committed cycle
    /api/since?n=N           the head and the cycles committed after the first N (the live view polls this)
    /api/cycle/ID            a cycle's record, its photographs with the box's opening in each, its state before
    /api/trace/ID            its load trace per cell, tared and thinned (orchestrator.display.load_trace)
    /api/findings[?refresh=1] the audit's findings by cycle; the first call starts the audit in the background
    /run/cycles/ID/FILE      a photograph of a cycle, as stored
    /thumb/cycles/ID/FILE?w= a JPEG thumbnail of it with the box's opening drawn

Only photographs of cycles the index holds are served (cycles/<id>/<file>.png|jpg, resolved inside the run's
cycles folder); requests whose Host header is not this server's loopback address are refused, so a web page
elsewhere cannot read the run through a name that resolves to 127.0.0.1.
"""

from __future__ import annotations

import gzip
import json
import math
import threading
from functools import lru_cache
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

from orchestrator.browse.page import page_html
from orchestrator.browse.runindex import AuditJob, RunIndex
from orchestrator.display import roi_polygon, thumbnail

HOST = "127.0.0.1"
DEFAULT_PORT = 8765
GZIP_MIN_BYTES = 2048
THUMB_WIDTHS = (96, 128, 160, 240, 320)


def _json_bytes(obj) -> bytes:
    def clean(o):  # JSON has no NaN or infinity: a non-finite number is sent as null
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        return o

    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(clean(obj), separators=(",", ":")).encode()


class BrowseServer(ThreadingHTTPServer):
    """One run's browser. `serve_forever()` serves it; `url` is where."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, index: RunIndex, audit: AuditJob | None, port: int = DEFAULT_PORT) -> None:
        super().__init__((HOST, port), Handler)
        self.index = index
        self.audit = audit
        self.page = page_html("server").encode()
        self.hosts = {f"{HOST}:{self.port}", f"localhost:{self.port}"}
        self._thumb = lru_cache(maxsize=512)(self._make_thumb)
        self._thumb_lock = threading.Lock()

    @property
    def port(self) -> int:
        return self.server_address[1]

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    def _make_thumb(self, rel: str, width: int) -> bytes:
        path = self.index.is_cycle_file(rel)
        if path is None:
            raise KeyError(rel)
        cycle_id, name = rel.split("/")[1:]
        entry = next((im for im in self.index.record(cycle_id).get("images") or [] if im.get("file") == name), None)
        return thumbnail(path, None if entry is None else roi_polygon(entry, self.index.box), width)

    def thumb(self, rel: str, width: int) -> bytes:
        with self._thumb_lock:
            return self._thumb(rel, width)


class Handler(BaseHTTPRequestHandler):
    server: BrowseServer
    server_version = "pspd-browse"
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the signature BaseHTTPRequestHandler calls
        pass  # a page load is dozens of requests: the terminal stays quiet

    def _send(self, status: int, body: bytes, ctype: str, cache: str = "no-store") -> None:
        gz = len(body) >= GZIP_MIN_BYTES and "gzip" in self.headers.get("Accept-Encoding", "") \
            and not ctype.startswith("image/")
        if gz:
            body = gzip.compress(body, compresslevel=5)
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.send_header("X-Content-Type-Options", "nosniff")
        if gz:
            self.send_header("Content-Encoding", "gzip")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, _json_bytes(obj), "application/json")

    def _error(self, status: HTTPStatus, why: str) -> None:
        self._json({"error": why}, status)

    def do_HEAD(self) -> None:  # noqa: N802 - http.server's naming
        self.do_GET()

    def do_POST(self) -> None:  # noqa: N802
        self._error(HTTPStatus.METHOD_NOT_ALLOWED, "the run browser only reads")

    do_PUT = do_DELETE = do_PATCH = do_POST

    def do_GET(self) -> None:  # noqa: N802
        if self.headers.get("Host") not in self.server.hosts:
            self._error(HTTPStatus.FORBIDDEN, "wrong Host: the browser answers only at " + self.server.url)
            return
        url = urlsplit(self.path)
        path, query = unquote(url.path), parse_qs(url.query)
        index = self.server.index
        try:
            if path == "/":
                self._send(200, self.server.page, "text/html; charset=utf-8")
            elif path == "/api/index":
                index.refresh()
                self._json({"head": index.head(), "index": index.compact(0)})
            elif path == "/api/since":
                n = self._int(query, "n", 0)
                if n is None:
                    return
                index.refresh()
                self._json({"head": index.head(), "index": index.compact(max(0, min(n, len(index.rows))))})
            elif path.startswith("/api/cycle/"):
                self._json(index.cycle(path.removeprefix("/api/cycle/")))
            elif path.startswith("/api/trace/"):
                self._json(index.trace(path.removeprefix("/api/trace/")))
            elif path == "/api/findings":
                self._findings("refresh" in query)
            elif path.startswith("/run/"):
                self._file(path.removeprefix("/run/"))
            elif path.startswith("/thumb/"):
                width = self._int(query, "w", 128)
                if width is None:
                    return
                if width not in THUMB_WIDTHS:
                    self._error(HTTPStatus.BAD_REQUEST, f"w: one of {THUMB_WIDTHS}")
                    return
                self._send(200, self.server.thumb(path.removeprefix("/thumb/"), width), "image/jpeg",
                           "max-age=3600")
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such page: {path}")
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page went away mid-answer
        except KeyError as e:
            self._error(HTTPStatus.NOT_FOUND, f"no committed cycle or photograph {e}")
        except (OSError, ValueError) as e:
            self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"{type(e).__name__}: {e}")

    def _int(self, query: dict, key: str, default: int) -> int | None:
        """The integer query parameter `key`, or None after answering 400 for one that is not."""
        try:
            return int(query.get(key, [str(default)])[0])
        except ValueError:
            self._error(HTTPStatus.BAD_REQUEST, f"{key}: not an integer")
            return None

    def _findings(self, again: bool) -> None:
        job = self.server.audit
        if job is None:
            self._json({"state": "off"})
            return
        if job.state == "idle" or (again and job.state != "running"):
            job.start()
        self._json(job.snapshot())

    def _file(self, rel: str) -> None:
        path = self.server.index.is_cycle_file(rel)
        if path is None:
            self._error(HTTPStatus.NOT_FOUND, f"not a photograph of a committed cycle: {rel}")
            return
        ctype = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
        # A committed cycle's files never change (audit's cycles.content holds them to their commit).
        self._send(200, path.read_bytes(), ctype, "max-age=3600, immutable")


def serve(run: Path, port: int = DEFAULT_PORT, audit: bool = True) -> BrowseServer:
    """A server for `run`, bound and ready; call `serve_forever()` (or run it in a thread) and `shutdown()`."""
    return BrowseServer(RunIndex(Path(run)), AuditJob(Path(run)) if audit else None, port)
