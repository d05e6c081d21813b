"""A stand-in IP camera for the tests: MJPEG over HTTP on loopback, ~100 frames/s.

    python tests/tools/mjpeg_server.py PORT VIDEO

Serves the first 60 frames of VIDEO (160x120 JPEG) in a loop as multipart/x-mixed-replace,
the format of most IP cameras' /video.mjpg, until killed.
"""

from __future__ import annotations

import http.server
import socketserver
import sys
import time

import cv2


def load_frames(video: str, count: int = 60) -> list[bytes]:
    cap = cv2.VideoCapture(video)
    frames = []
    while len(frames) < count:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.imencode(".jpg", cv2.resize(f, (160, 120)))[1].tobytes())
    cap.release()
    return frames


def main(port: int, video: str) -> None:
    frames = load_frames(video)

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - the http.server API
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            i = 0
            try:
                while True:
                    jpg = frames[i % len(frames)]
                    i += 1
                    self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                     + str(len(jpg)).encode() + b"\r\n\r\n" + jpg + b"\r\n")
                    time.sleep(0.01)
            except (BrokenPipeError, ConnectionResetError):
                pass

        def log_message(self, *args) -> None:
            pass

    class Server(socketserver.ThreadingMixIn, http.server.HTTPServer):
        daemon_threads = True
        allow_reuse_address = True

    Server(("127.0.0.1", port), Handler).serve_forever()


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2])
