"""The simulated camera's web server: its photos over plain HTTP on 127.0.0.1, as cameras with a web
interface serve them (their CAMERA_IMAGE_CAPTURED.file_url is then an ``http://`` URL).

A real `http.server.ThreadingHTTPServer` on an ephemeral port, in its own thread; files come from the
same mapping the MAVLink FTP server serves (a callable, asked on every request).
"""

from __future__ import annotations

import http.server
import threading
import urllib.parse
from collections.abc import Callable, Mapping


class PhotoHttpServer:
    """``GET /DCIM/IMG_0001.JPG`` → the file, with its Content-Length; 404 for anything else."""

    def __init__(self, files: Callable[[], Mapping[str, bytes]], host: str = "127.0.0.1"):
        self._files = files
        self.requests = 0
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - the http.server API
                server.requests += 1
                data = server._files().get(urllib.parse.unquote(urllib.parse.urlsplit(self.path).path))
                if data is None:
                    self.send_error(404, "no such photo")
                    return
                self.send_response(200)
                self.send_header("Content-Type", "image/jpeg")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *args) -> None:  # quiet: the tests read the daemon's log, not ours
                pass

        self._httpd = http.server.ThreadingHTTPServer((host, 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="sim-camera-http", daemon=True)

    def start(self) -> "PhotoHttpServer":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(2.0)

    def url(self, path: str) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}{urllib.parse.quote(path)}"
