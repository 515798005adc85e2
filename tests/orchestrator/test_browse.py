"""`browse` in a real headless Chromium: the list of cycles and fills, stepping through a fill's states (the image
changes), the filters, the live view while a run is being written, the static page; and the server's limits
(loopback only, nothing outside the run's photographs). Every page test: every image loads, no console error.
"""

from __future__ import annotations

import http.client
import socket
import threading
from pathlib import Path

import pytest

from drivers.description import RigDescription
from orchestrator.browse.cli import browse_main
from orchestrator.browse.runindex import AuditJob, RunIndex
from orchestrator.browse.server import BrowseServer
from orchestrator.browse.static import write_static
from orchestrator.run import RunWriter
from orchestrator.synthetic import RunBuilder, RunSpec, make_run, protocol_for, rig_config
from tests.browser import browser  # noqa: F401  (the pytest fixture)

FIRST_VIEW = "#views img"


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """2 positions × 2 fills × 4 dumps, one cycle with a black photograph and one with an unstable reading."""
    return make_run(tmp_path_factory.mktemp("browse"), RunSpec())


class Served:
    def __init__(self, run: Path, audit: bool = True) -> None:
        self.server = BrowseServer(RunIndex(run), AuditJob(run) if audit else None, port=0)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)

    def get(self, path: str, host: str | None = None, method: str = "GET") -> tuple[int, bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.server.port, timeout=10)
        conn.putrequest(method, path, skip_host=True)
        conn.putheader("Host", host or f"127.0.0.1:{self.server.port}")
        conn.endheaders()
        r = conn.getresponse()
        body = r.read()
        conn.close()
        return r.status, body


@pytest.fixture(scope="module")
def served(run):
    s = Served(run)
    yield s
    s.close()


def _src(page) -> str:
    return page.page.eval_on_selector(FIRST_VIEW, "i => i.src")


def _step(page, key: str) -> str:
    """Press `key` and wait until the first view shows another photograph, loaded; returns its src."""
    old = _src(page)
    page.page.keyboard.press(key)
    page.page.wait_for_function("([sel, old]) => { const i = document.querySelector(sel); "
                                "return i && i.src !== old && i.complete && i.naturalWidth > 0; }", arg=[FIRST_VIEW, old])
    return _src(page)


def _shown(page) -> str:
    return page.page.inner_text("#shown")


def _settled(page) -> None:
    """Wait until the state last asked for is drawn, its filmstrip included."""
    page.page.wait_for_function("document.body.dataset.shown && "
                                "document.body.dataset.shown === document.body.dataset.showing")


def test_page_lists_the_run_steps_through_a_fill_and_filters(served, browser):
    page = browser.open(served.server.url)
    page.page.wait_for_selector("body[data-ready=list]")
    assert _shown(page) == "showing 16 of 16 cycles"
    page.page.wait_for_function("document.querySelectorAll('#views img').length === 3")
    assert "before_" in _src(page), "a fill opens on the empty box at tare"
    assert page.page.inner_text("#stateinfo") == "state 0 of 4"
    page.check(min_images=3)

    seen = [_src(page)]
    for _ in range(4):
        seen.append(_step(page, "ArrowRight"))
    assert len(set(seen)) == 5 and all("after_" in s for s in seen[1:])
    assert page.page.inner_text("#stateinfo") == "state 4 of 4"
    assert _step(page, "ArrowLeft") == seen[3]
    page.page.click("#strip figure[data-k='0']")
    page.page.wait_for_function(f"document.querySelector('{FIRST_VIEW}').src === {seen[0]!r}")
    page.page.wait_for_selector("#trace svg polyline")
    assert page.page.locator("#trace svg polyline").count() == 4
    _settled(page)
    page.check(min_images=3 + 5)  # the views and the fill's filmstrip

    page.page.wait_for_function("document.querySelector('#auditstate').textContent.startsWith('audit of')")
    page.page.select_option("#fvalid", "0")
    assert _shown(page) == "showing 2 of 16 cycles"
    page.page.select_option("#fpos", "2")
    assert _shown(page) == "showing 1 of 16 cycles"
    page.page.select_option("#fpos", "1")
    page.page.select_option("#fvalid", "")
    assert _shown(page) == "showing 8 of 16 cycles"
    page.page.click(".tabs button[data-mode=fills]")
    assert _shown(page) == "showing 2 of 4 fills"
    page.page.select_option("#fpos", "")
    page.page.select_option("#ffind", "any")
    assert _shown(page) == "showing 1 of 4 fills", "the unstable cycle's note"
    page.page.click("#spacer .row")
    page.page.wait_for_function("document.body.dataset.showing === '1.1.2/0'")
    _settled(page)
    assert "mass.fill" in page.page.inner_text("#cfind"), "the fill's own finding, shown with its cycles"
    page.check(min_images=3 + 5)


def test_the_server_answers_on_loopback_only_and_serves_only_the_runs_photographs(served, run):
    assert served.server.server_address[0] == "127.0.0.1"
    cid = served.server.index.rows[0]["cycle_id"]
    assert served.get(f"/run/cycles/{cid}/before_long_side.png")[0] == 200
    assert served.get(f"/thumb/cycles/{cid}/before_long_side.png?w=128")[1][:2] == b"\xff\xd8"
    for path in ("/run/manifest.json", "/run/../manifest.json", f"/run/cycles/{cid}/../../manifest.json",
                 f"/run/cycles/{cid}/cycle.json", f"/run/cycles/{cid}/loads.npz", "/run/cycles/nope/a.png",
                 "/run/%2e%2e/manifest.json", f"/run/cycles/{cid}/%2e%2e/%2e%2e/manifest.json", "/etc/passwd"):
        status, body = served.get(path)
        assert status == 404 and b"format_version" not in body, path
    link = run / "cycles" / cid / "elsewhere.png"
    link.symlink_to("/etc/hostname")
    try:
        assert served.get(f"/run/cycles/{cid}/elsewhere.png")[0] == 404
    finally:
        link.unlink()
    assert served.get("/api/index", host="evil.example:80")[0] == 403
    assert served.get("/api/index", method="POST")[0] == 405
    assert served.get("/api/cycle/nope")[0] == 404
    assert served.get("/api/since?n=x")[0] == 400 and served.get(f"/thumb/cycles/{cid}/a.png?w=7")[0] == 400


def test_the_live_view_shows_each_cycle_as_it_commits(browser, tmp_path):
    spec = RunSpec(positions=2, fills_per_position=1, dumps_per_fill=3, invalid=False, run_id="run-live")
    w = RunWriter.create(tmp_path, protocol_for(spec).model_dump(mode="json"), rig_config(), spec.seed,
                         RigDescription().dump_points_box()[:2].tolist(), run_id=spec.run_id)
    b = RunBuilder(w, spec, session=1)
    b.fill(1, 2)
    s = Served(w.layout.root, audit=False)
    try:
        page = browser.open(s.server.url)
        page.page.wait_for_selector("body[data-ready=list]")
        assert page.page.is_checked("#follow") and page.page.is_visible("#live")
        assert _shown(page) == "showing 2 of 2 cycles"
        newest = b.fill(2, 3)[-1]["cycle_id"]  # committed while the page is open
        page.page.wait_for_function("document.querySelector('#shown').textContent === 'showing 5 of 5 cycles'")
        page.page.wait_for_function(f"document.querySelector('{FIRST_VIEW}') && "
                                    f"document.querySelector('{FIRST_VIEW}').src.includes({newest!r})")
        assert "after dump 3" in page.page.inner_text("#title")
        _settled(page)
        w.finish("complete", "all cycles done")
        page.page.wait_for_function("document.querySelector('#status').textContent.startsWith('complete')")
        assert not page.page.is_visible("#live")
        page.check(min_images=3)
    finally:
        s.close()


def test_the_static_page_works_from_files(run, browser, tmp_path):
    index = RunIndex(run)
    page_path = write_static(index, tmp_path / "static")
    page = browser.open(page_path.as_uri())
    page.page.wait_for_selector("body[data-ready=list]")
    page.page.wait_for_function("document.querySelector('#auditstate').textContent.startsWith('audit of')")
    page.page.wait_for_function("document.querySelectorAll('#views img').length === 3")
    first = _src(page)
    assert _step(page, "ArrowRight") != first
    page.page.wait_for_selector("#trace svg polyline")
    _settled(page)
    page.check(min_images=3 + 5)


def test_the_command_says_how_it_is_used_and_refuses_what_it_cannot_do(run, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        browse_main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "Exit codes" in text and "default 8765" in text and "127.0.0.1" in text
    assert browse_main([str(tmp_path / "nothing")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        assert browse_main([str(run), "--port", str(taken.getsockname()[1]), "--no-audit"]) == 1
    assert "cannot listen" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        browse_main([str(run), "--port", "70000"])
    assert e.value.code == 2
