"""The screen's server against other web pages, idle and slow sockets and bad input (issue 10 item 4)."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time

import pytest

from app.cli import _read_token
from app.config import load_config
from app.errors import InputError
from app.hmi import http
from app.hmi.server import allowed_hosts, check_bind, create_app
from app.hmi.service import CellService
from tests.hmi_support import ThreadServer, request, try_state, until


@pytest.fixture
def server(make_config, tmp_path):
    service = CellService(load_config(make_config({"robot": {"realtime_factor": 0.05,
                                                             "event_log": str(tmp_path / "robot.log")}})),
                          read_tcp=False)
    srv = ThreadServer(service, request_timeout_s=1.5)
    yield srv
    srv.close()


def test_the_rebinding_request_is_refused(server):
    # after DNS rebinding, attacker.example resolves to this address and the page is "same-origin"
    status, body = request(server.port, "POST", "/api/calibrate", {},
                           headers={"Host": f"attacker.example:{server.port}"})
    assert status == 421 and "answers only to" in body["error"]
    status, _ = request(server.port, "GET", "/api/state", headers={"Host": f"attacker.example:{server.port}"})
    assert status == 421  # not even the state leaks to such a page
    assert server.service.state()["run"] == 0


def test_a_host_with_the_wrong_port_is_refused(server):
    status, _ = request(server.port, "GET", "/api/state", headers={"Host": f"127.0.0.1:{server.port + 1}"})
    assert status == 421
    assert request(server.port, "GET", "/api/state", headers={"Host": f"localhost:{server.port}"})[0] == 200


def test_configured_server_names_are_the_only_other_names():
    hosts = allowed_hosts("127.0.0.28", ["cell-7.plant.local"])
    assert hosts >= {"127.0.0.28", "localhost", "cell-7.plant.local"}
    assert "attacker.example" not in hosts
    assert allowed_hosts("10.1.2.3", []) == {"10.1.2.3"}  # off loopback: only the address itself


def test_a_post_from_another_origin_is_refused(server):
    status, body = request(server.port, "POST", "/api/calibrate", {},
                           headers={"Origin": "http://evil.example", "Host": f"127.0.0.1:{server.port}"})
    assert status == 403 and "another web page" in body["error"]
    status, _ = request(server.port, "POST", "/api/calibrate", {}, headers={"Origin": "null"})
    assert status == 403
    status, _ = request(server.port, "POST", "/api/abort", headers={"Sec-Fetch-Site": "cross-site"})
    assert status == 403
    assert server.service.state()["run"] == 0


def test_a_post_from_the_page_itself_is_accepted(server):
    origin = f"http://127.0.0.1:{server.port}"
    status, _ = request(server.port, "POST", "/api/abort", headers={"Origin": origin, "Sec-Fetch-Site": "same-origin"})
    assert status == 200


def test_posts_without_the_page_header_are_refused(make_config):
    service = CellService(load_config(make_config()), read_tcp=False)
    client = create_app(service).test_client()
    refused = client.post("/api/calibrate")  # what another site's form could send
    assert refused.status_code == 403 and "X-Tcpcal-Request" in refused.get_json()["error"]
    assert service.state()["status"] == "ready"


def test_a_non_ascii_authorization_header_is_a_bad_request(make_config):
    service = CellService(load_config(make_config()), read_tcp=False)
    for token in (None, "s3cret"):
        client = create_app(service, token=token).test_client()
        resp = client.get("/api/state", headers={"Authorization": "Bearer s3crét".encode().decode("latin-1")})
        assert resp.status_code == 400 and "not ASCII" in resp.get_json()["error"]


def test_token_is_required_off_loopback(make_config):
    service = CellService(load_config(make_config()), read_tcp=False)
    with pytest.raises(InputError):
        check_bind("0.0.0.0", None)
    check_bind("127.0.0.5", None)
    check_bind("0.0.0.0", "s3cret")
    client = create_app(service, token="s3cret").test_client()
    assert client.get("/").status_code == 200  # the page itself; it passes ?token= on to the API
    assert client.get("/api/state").status_code == 401
    assert client.get("/api/state", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.get("/api/state", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.post("/api/abort", headers={"X-Tcpcal-Request": "1",
                                              "Authorization": "Bearer s3cret"}).status_code == 200


def test_the_token_comes_from_a_private_file_or_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("TCPCAL_TOKEN", "from-env")
    assert _read_token(None) == "from-env"
    f = tmp_path / "token"
    f.write_text("from-file\n")
    f.chmod(0o600)
    assert _read_token(str(f)) == "from-file"
    f.chmod(0o644)
    with pytest.raises(InputError, match="readable by every user"):
        _read_token(str(f))
    f.chmod(0o600)
    f.write_text("")
    with pytest.raises(InputError, match="one token"):
        _read_token(str(f))
    with pytest.raises(InputError, match="cannot read"):
        _read_token(str(tmp_path / "missing"))


def test_the_idle_socket_flood_does_not_starve_abort(server):
    flood = []
    try:
        for _ in range(150):  # more than the connection limit, none of them ever sends a byte
            s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
            flood.append(s)
        server.service.start()
        server.service.wait_for({"moving"}, 30)
        status, body = request(server.port, "POST", "/api/abort", timeout=5)
        assert status == 200 and body["stop_sent"] is True
        assert server.service.wait(30) and server.service.state()["status"] == "aborted"
        assert server.server.evicted >= 150 - server.server.adj.connection_limit
    finally:
        for s in flood:
            s.close()


@pytest.mark.parametrize("outlives_close", [False, True])
def test_a_request_in_flight_when_the_server_closes_ends_without_a_traceback(caplog, monkeypatch, outlives_close):
    """A stop while a request is being served: close() lets it finish (up to CLOSE_WAIT_S); one that takes
    longer finds the server gone and ends quietly, never with waitress's "Exception when servicing"."""
    monkeypatch.setattr(http, "CLOSE_WAIT_S", 0.2)
    entered, release = threading.Event(), threading.Event()

    def app(environ, start_response):
        entered.set()
        release.wait(10)
        start_response("200 OK", [("Content-Type", "text/plain")])
        return [b"ok"]

    server = http.make_server(app, "127.0.0.1", 0)
    loop = threading.Thread(target=server.run, daemon=True)
    loop.start()
    client = socket.create_connection(("127.0.0.1", int(server.effective_port)), timeout=10)
    client.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    assert entered.wait(10)
    server.stopping.set()
    loop.join(5)
    with caplog.at_level(logging.WARNING):
        if outlives_close:
            server.close()  # the request is still blocked in the application
            release.set()
        else:
            closer = threading.Thread(target=server.close)
            closer.start()
            release.set()
            closer.join(5)
            assert not closer.is_alive()
        until(lambda: not server.task_dispatcher.threads, "the request thread to end", timeout=10)
    with contextlib.suppress(OSError):
        client.close()
    assert "Exception when servicing" not in caplog.text
    assert "Bad file descriptor" not in caplog.text


def test_a_trickling_client_is_cut_off(server):
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    try:
        s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        t0 = time.monotonic()
        closed = False
        while time.monotonic() - t0 < 8:
            try:
                s.sendall(b"X-Slow: 1\r\n")  # a byte now and then keeps waitress's idle timer happy
            except OSError:
                closed = True
                break
            s.settimeout(0.3)
            try:
                if s.recv(1024) == b"":
                    closed = True
                    break
            except TimeoutError:
                pass
        assert closed, "the server kept a connection that never finished its request"
    finally:
        s.close()
    assert try_state(server.port) is not None


def test_unknown_paths_and_bad_bodies_are_json_errors(server):
    status, body = request(server.port, "GET", "/nope")
    assert status == 404 and "error" in body
    status, body = request(server.port, "POST", "/api/calibrate", {"kind": "dance"})
    assert status == 400 and "kind" in body["error"]
    status, body = request(server.port, "POST", "/api/accept", {"run_id": "seven"})
    assert status == 400


def test_history_pages_through_runs(server):
    until(lambda: server.service.state() is not None, "the service")
    status, rows = request(server.port, "GET", "/api/history?limit=5")
    assert status == 200 and rows == []
    status, _ = request(server.port, "GET", "/api/history?limit=x")
    assert status == 400


def test_page_and_its_files_have_no_external_assets(make_config):
    service = CellService(load_config(make_config()), read_tcp=False)
    client = create_app(service).test_client()
    html = client.get("/").get_data(as_text=True)
    assert "Calibrate" in html and "Abort" in html
    for path in ("/", "/screen.css", "/screen.js", "/sw.js"):
        resp = client.get(path)
        assert resp.status_code == 200, path
        text = resp.get_data(as_text=True).replace("http://www.w3.org/2000/svg", "").replace("http://host:port", "")
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, path
    assert "frame-ancestors 'none'" in client.get("/").headers["Content-Security-Policy"]
