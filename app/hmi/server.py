"""HTTP for the cell screen: the page, and a small JSON API the page (and scripts) use.

Binds to loopback by default. Any other address needs a token, sent as ``Authorization: Bearer …``
(the page passes on ``?token=`` from its own address).
"""

from __future__ import annotations

import hmac
import ipaddress
from importlib import resources

from flask import Flask, Response, jsonify, request

from app.errors import InputError
from app.hmi.service import Busy, CellService

REQUEST_HEADER = "X-Tcpcal-Request"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def create_app(service: CellService, token: str | None = None) -> Flask:
    app = Flask(__name__, static_folder=None)
    page = resources.files("app.hmi").joinpath("static/index.html").read_text(encoding="utf-8")

    @app.before_request
    def _auth():
        if request.method == "POST" and request.headers.get(REQUEST_HEADER) != "1":
            # a plain cross-site form or fetch cannot set this header: no other page can move the robot
            return jsonify(error=f"POST requests need the header {REQUEST_HEADER}: 1"), 403
        if token is None or request.path == "/":
            return None
        sent = request.headers.get("Authorization", "").removeprefix("Bearer ").strip()
        if not hmac.compare_digest(sent, token):
            return jsonify(error="a token is required: send Authorization: Bearer <token>"), 401
        return None

    @app.get("/")
    def index():
        return Response(page, mimetype="text/html")

    @app.get("/api/state")
    def state():
        return jsonify(service.state())

    @app.post("/api/calibrate")
    def start():
        try:
            run = service.start()
        except Busy as exc:
            return jsonify(error=str(exc)), 409
        return jsonify(run=run), 202

    @app.post("/api/abort")
    def abort():
        return jsonify(aborted=service.abort())

    @app.post("/api/accept")
    def accept():
        return _decide(True)

    @app.post("/api/reject")
    def reject():
        return _decide(False)

    def _decide(accepted: bool):
        try:
            service.decide(accepted)
        except Busy as exc:
            return jsonify(error=str(exc)), 409
        return jsonify(accepted=accepted)

    @app.get("/api/history")
    def history():
        return jsonify(service.history())

    return app


def check_bind(host: str, token: str | None) -> None:
    if not is_loopback(host) and not token:
        raise InputError(f"--host: binding to {host} (not loopback) requires --token (or TCPCAL_TOKEN)")


def serve_forever(service: CellService, host: str, port: int, token: str | None) -> None:
    from waitress import serve

    check_bind(host, token)
    serve(create_app(service, token), host=host, port=port, threads=8, ident="tcpcal")
