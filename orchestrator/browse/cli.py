"""`browse`: look at a run in a web browser: its fills and cycles, a fill's states in order, each cycle's
photographs (the box's opening outlined), load trace and audit findings; filter by position, validity or finding.

Examples:
    browse runs/20261212-145000-ae51f6               # serve it at http://127.0.0.1:8765/ until Ctrl+C
    browse runs/R --port 0                            # on any free port (printed)
    browse runs/R --open                              # and open it in the desktop's web browser
    browse runs/R --static /tmp/browse-R              # write it as files: open /tmp/browse-R/index.html
    browse runs/R --no-audit                          # without the audit's findings

While `collect` writes the run, the served page is a live view: it shows each cycle as it commits ("show the
newest cycle"; on by default for a running run). The server listens on 127.0.0.1 only and only reads the run. The
audit runs in the background once the page has loaded (seconds for a small run, about a minute for 9 000 cycles);
its findings then fill the finding filter. Arrow keys step through a fill's states.

Output: the page's address (served) or its index.html (--static) on stdout; progress and errors on stderr.

Exit codes: 0 stopped with Ctrl+C, or the static page written; 1 cannot listen on the port, or cannot write DIR;
2 usage error, or RUN is not a run directory this software reads.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from orchestrator import verbs

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port}: a port is 0…65535 (0: any free one)")
    return port


def _parser() -> argparse.ArgumentParser:
    from orchestrator.browse.server import DEFAULT_PORT, HOST

    p = verbs.parser("browse", __doc__)
    p.add_argument("run", type=Path, metavar="RUN", help="the run directory")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help=f"port on {HOST} (default {DEFAULT_PORT}; 0: any free one)")
    p.add_argument("--open", action="store_true", help="open the page in the desktop's web browser")
    p.add_argument("--static", type=Path, metavar="DIR", help="write the page and its data as files under DIR "
                   "instead of serving (no live view; the photographs stay in the run)")
    p.add_argument("--no-audit", action="store_true", help="do not audit the run (no findings, no finding filter)")
    return p


def _err(message: str) -> None:
    print(f"browse: {message}", file=sys.stderr, flush=True)


def browse_main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from orchestrator.browse.runindex import AuditJob, NotARun, RunIndex

    try:
        index = RunIndex(args.run)
    except NotARun as e:
        _err(str(e))
        return EXIT_USAGE
    if args.static is not None:
        from orchestrator.browse.static import write_static

        try:
            page = write_static(index, args.static, audit=not args.no_audit)
        except OSError as e:
            _err(f"cannot write {args.static}: {e.strerror or e}")
            return EXIT_FAILED
        print(page, flush=True)
        return EXIT_OK
    from orchestrator.browse.server import HOST, BrowseServer

    try:
        server = BrowseServer(index, None if args.no_audit else AuditJob(index.root), args.port)
    except OSError as e:
        _err(f"cannot listen on {HOST}:{args.port}: {e.strerror or e} (another browse? try --port 0)")
        return EXIT_FAILED
    head = index.head()
    print(f"browse {head['run_id']} ({head['cycles']} cycles, {head['status']}): {server.url}  (Ctrl+C stops)",
          file=sys.stderr, flush=True)
    print(server.url, flush=True)  # the one result, alone on stdout
    if args.open:
        import webbrowser

        webbrowser.open(server.url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(browse_main())
