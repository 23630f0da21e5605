"""The simulator's HTTP servers (the camera service, the truth channel): one listen backlog, one error log."""

from __future__ import annotations

import logging
from http.server import ThreadingHTTPServer

logger = logging.getLogger(__name__)


class SimHttpServer(ThreadingHTTPServer):
    """A threading HTTP server whose request threads never hold up shutdown.

    ``request_queue_size``: socketserver's backlog of 5 makes a burst of connections (a browser, a slow
    client or a scan) wait seconds in SYN retries before a request is even accepted."""

    request_queue_size = 128
    daemon_threads = True
    what = "simulator HTTP server"

    def handle_error(self, request: object, client_address: object) -> None:
        # a request the handler did not expect: logged (socketserver would print to stderr), never fatal
        logger.warning("%s: request from %s failed", self.what, client_address, exc_info=True)
