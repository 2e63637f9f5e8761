"""Transport safety: every command that listens refuses plaintext beyond loopback (one line
naming the address and the fix, before anything is written or bound) unless told
``--insecure``, and then warns at every start; TLS works end to end on loopback.

Nothing here binds an address other than 127.0.0.1: the refusals and warnings are checked
on starts that end before binding (an unreachable Ray cluster, an unusable store).
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import grpc
import pytest
from helpers import load_labeler_serve, prefdist_command, self_signed

from prefdist.services.auth import Identity, Role, generate_tokens, metadata
from prefdist.services.server import InsecureListen, ServerConfig, ServiceHost, is_loopback
from prefdist.v1 import labeling_pb2 as pb
from prefdist.v1 import labeling_pb2_grpc as pb_grpc

ROOT = Path(__file__).resolve().parent.parent
TIMEOUT = 120
BEYOND = ["0.0.0.0:0", "[::]:50051", "192.0.2.7:50051", "labels.example.org:443"]


serve = load_labeler_serve()


def run(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(argv), cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT)


def stderr_lines(result: subprocess.CompletedProcess[str]) -> list[str]:
    assert "Traceback" not in result.stderr, result.stderr
    return result.stderr.strip().splitlines()


# -- what counts as loopback ---------------------------------------------------------------------

@pytest.mark.parametrize(("host", "loopback"), [
    ("127.0.0.1", True), ("127.3.2.1", True), ("localhost", True), ("LocalHost", True),
    ("::1", True), ("[::1]", True), ("[::ffff:127.0.0.1]", True),
    ("0.0.0.0", False), ("[::]", False), ("192.0.2.7", False), ("10.1.2.3", False),
    ("[2001:db8::1]", False), ("[::ffff:192.0.2.7]", False), ("example.org", False),
    ("localhost.example.org", False), ("", False)])
def test_is_loopback(host: str, loopback: bool) -> None:
    assert is_loopback(host) is loopback
    assert serve.is_loopback(host) is loopback  # the web labeler's own copy agrees


@pytest.mark.parametrize("listen", BEYOND)
def test_the_server_refuses_plaintext_beyond_loopback_before_binding(listen: str) -> None:
    config = ServerConfig(listen=listen)
    with pytest.raises(InsecureListen, match=(
            f"refusing to listen on {re.escape(listen)} without TLS: .*clear text. Give "
            r"--tls-cert PEM --tls-key PEM, listen on 127\.0\.0\.1.*or pass --insecure")):
        ServiceHost([], config)
    # With TLS, or explicitly insecure, it may (checked without binding).
    ServerConfig(listen=listen, tls_cert="c.pem", tls_key="k.pem").check_transport()
    assert ServerConfig(listen=listen, tls_cert="c.pem", tls_key="k.pem").insecure_warning() \
        is None
    insecure = ServerConfig(listen=listen, insecure=True)
    insecure.check_transport()
    warning = insecure.insecure_warning()
    assert warning is not None and warning.startswith(
        f"warning: serving on {listen} without TLS (--insecure)")


def test_loopback_needs_neither_tls_nor_a_warning() -> None:
    for listen in ("127.0.0.1:0", "localhost:0", "[::1]:0"):
        config = ServerConfig(listen=listen)
        config.check_transport()
        assert config.insecure_warning() is None


# -- prefdist train ----------------------------------------------------------------------------

def test_train_refuses_plaintext_beyond_loopback(tmp_path: Path) -> None:
    run_dir, listen = tmp_path / "run", "0.0.0.0:50051"
    result = run(*prefdist_command("train", "pendulum", "--feedback", "human", "--listen",
                                   listen, "--run-dir", str(run_dir), "--steps", "1000"),
                 cwd=tmp_path)
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = stderr_lines(result)
    assert lines == [f"prefdist: refusing to listen on {listen} without TLS: bearer tokens and "
                     "labels would cross the network in clear text. Give --tls-cert PEM "
                     "--tls-key PEM, listen on 127.0.0.1 (an SSH tunnel reaches it), or pass "
                     "--insecure to serve plaintext anyway"], lines
    assert sorted(tmp_path.iterdir()) == []  # no run directory, nothing else


def test_train_with_insecure_warns_before_it_starts(tmp_path: Path) -> None:
    # An unreachable Ray cluster ends the start right after the warning, before any bind.
    run_dir = tmp_path / "run"
    result = run(*prefdist_command("train", "pendulum", "--listen", "0.0.0.0:0", "--insecure",
                                   "--address", "127.0.0.1:1", "--run-dir", str(run_dir),
                                   "--steps", "1000"), cwd=tmp_path)
    assert result.returncode == 2, (result.stdout, result.stderr)
    warning, refusal = stderr_lines(result)
    assert warning.startswith("prefdist: warning: serving on 0.0.0.0:0 without TLS "
                              "(--insecure): bearer tokens and labels cross the network in "
                              "clear text"), warning
    assert refusal.startswith("prefdist: cannot reach a Ray cluster at '127.0.0.1:1'"), refusal
    assert sorted(tmp_path.iterdir()) == []


# -- the standalone server ---------------------------------------------------------------------

def standalone(tmp_path: Path, *args: str) -> list[str]:
    tokens = tmp_path / "tokens.json"
    if not tokens.exists():
        generate_tokens(tokens, [Identity("oracle", Role.ORACLE)])
    return [sys.executable, "-m", "prefdist.services.standalone", "--tokens", str(tokens),
            *args]


def test_standalone_refuses_plaintext_beyond_loopback(tmp_path: Path) -> None:
    store = tmp_path / "labels.sqlite"
    result = run(*standalone(tmp_path, "--store", str(store), "--listen", "0.0.0.0:0"),
                 cwd=tmp_path)
    assert result.returncode == 2, (result.stdout, result.stderr)
    (line,) = stderr_lines(result)
    assert line.startswith("standalone: refusing to listen on 0.0.0.0:0 without TLS"), line
    assert "--insecure" in line and "--tls-cert" in line
    assert not store.exists()


def test_standalone_with_insecure_warns_at_start(tmp_path: Path) -> None:
    # A directory is no store: the start ends after the warning, before any bind.
    result = run(*standalone(tmp_path, "--store", str(tmp_path), "--listen", "0.0.0.0:0",
                             "--insecure"), cwd=tmp_path)
    assert result.returncode == 2, (result.stdout, result.stderr)
    warning, refusal = stderr_lines(result)
    assert warning.startswith("standalone: warning: serving on 0.0.0.0:0 without TLS "
                              "(--insecure)"), warning
    assert refusal.startswith("standalone: cannot open label store"), refusal


def test_standalone_serves_over_tls_end_to_end(tmp_path: Path) -> None:
    cert, key = self_signed(tmp_path)
    port_file = tmp_path / "port"
    proc = subprocess.Popen(
        standalone(tmp_path, "--store", str(tmp_path / "labels.sqlite"), "--listen",
                   "127.0.0.1:0", "--tls-cert", str(cert), "--tls-key", str(key),
                   "--port-file", str(port_file), "--depth", "4", "--pool", "8"),
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not port_file.exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        address = f"127.0.0.1:{int(port_file.read_text())}"
        token = json.loads((tmp_path / "tokens.json").read_text())[
            "tokens"][0]["token"]
        credentials = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        with grpc.secure_channel(address, credentials) as channel:
            stub = pb_grpc.LabelingServiceStub(channel)
            q = stub.LeaseQuery(pb.LeaseQueryRequest(), metadata=metadata(token),
                                timeout=10).query
            label = stub.SubmitLabel(pb.SubmitLabelRequest(
                query_id=q.query_id, choice=pb.CHOICE_LEFT, request_id=uuid.uuid4().hex),
                metadata=metadata(token), timeout=10).label
            assert label.labeler_id == "oracle"
        with grpc.insecure_channel(address) as plain, pytest.raises(grpc.RpcError) as info:
            pb_grpc.LabelingServiceStub(plain).GetIdentity(
                pb.GetIdentityRequest(), metadata=metadata(token), timeout=3)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, (out, err)
    assert "warning" not in err, err  # loopback with TLS: nothing to warn about


# -- the web labeler ---------------------------------------------------------------------------

@pytest.mark.parametrize("listen", BEYOND)
def test_the_web_labeler_refuses_plain_http_beyond_loopback(listen: str) -> None:
    with pytest.raises(ValueError, match=(
            f"refusing to serve the page on {re.escape(listen)} over plain HTTP: .*clear "
            r"text. Give --tls-cert PEM --tls-key PEM, listen on 127\.0\.0\.1, or pass "
            "--insecure")):
        serve.make_server("127.0.0.1:1", listen)


def test_the_web_labeler_command_refuses_in_one_line(capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    assert serve.main(["--target", "127.0.0.1:1", "--listen", "0.0.0.0:0"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("error: refusing to serve the page on 0.0.0.0:0 over plain HTTP")


def test_the_web_labeler_warns_of_what_crosses_a_network_in_clear_text() -> None:
    assert serve.plaintext_warnings("127.0.0.1:50051", "127.0.0.1:8080", None, None) == []
    assert serve.plaintext_warnings("localhost:50051", "[::1]:0", None, None) == []
    page, service = serve.plaintext_warnings("192.0.2.7:50051", "0.0.0.0:8080", None, None)
    assert page.startswith("warning: serving the page on 0.0.0.0:8080 over plain HTTP "
                           "(--insecure)")
    assert service.startswith("warning: talking to 192.0.2.7:50051 without TLS (no --tls-ca)")
    assert serve.plaintext_warnings("192.0.2.7:50051", "0.0.0.0:8443", "ca.pem",
                                    "cert.pem") == []
