"""Security of the ``asternav-onboard`` binary against real peers on loopback (docs/security.md):

- MAVLink 2 signing against pymavlink (:class:`asternav.autopilot.FakeAutopilot` with a key);
- Zenoh over TLS with certificates made here by the ``openssl`` CLI, plain and mutual;
- publish-only: no subscriber, queryable, admin space or liveliness token beyond the camera's;
- no secret in the logs (at debug level) or in any telemetry message.

The binary must be built with the ``tls`` feature (``make onboard`` does).
"""

from __future__ import annotations

import base64
import json
import secrets
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from asternav.autopilot import FakeAutopilot
from test_onboard import (
    HEARTBEAT_TIMEOUT_S,
    MODEL,
    PERCEPTION_TIMEOUT_S,
    REPO,
    START_TIMEOUT_S,
    free_port,
    moving,
    onboard_binary,
    runtime_env,
    wait_setpoints,
    write_config,
)

zenoh = pytest.importorskip("zenoh")

SIGNING_REFUSAL = "MAVLink signing: ignoring"


@dataclass
class Runtime:
    """A running ``asternav-onboard``; stderr is kept as bytes to search it for raw secrets."""

    process: subprocess.Popen[bytes]
    prefix: str
    endpoint: str

    def stop(self, timeout_s: float = 15.0) -> bytes:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            _, stderr = self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            _, stderr = self.process.communicate()
            pytest.fail(f"asternav-onboard ignored SIGINT:\n{stderr.decode(errors='replace')}")
        assert self.process.returncode == 0, stderr.decode(errors="replace")
        return stderr


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Callable[..., Runtime]]:
    started: list[Runtime] = []

    def start(
        *, mavlink_port: int, scheme: str = "tcp", log: str = "info,zenoh=error", **sections: Any
    ) -> Runtime:
        zenoh_port = free_port()
        prefix = f"sec{zenoh_port}"
        endpoint = f"{scheme}/127.0.0.1:{zenoh_port}"
        config: dict[str, dict[str, Any]] = {
            "camera": {"source": "synthetic", "rate_hz": 20.0},
            "perception": {"model": MODEL, "threads": 1},
            "control": {"perception_timeout_s": PERCEPTION_TIMEOUT_S},
            "mavlink": {
                "url": f"udpout:127.0.0.1:{mavlink_port}",
                "heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S,
            },
            "telemetry": {"prefix": prefix, "listen": [endpoint], "stats_rate_hz": 2.0},
        }
        for section, keys in sections.items():
            config.setdefault(section, {}).update(keys)
        path = write_config(tmp_path / f"onboard-{zenoh_port}.toml", config)
        env = runtime_env()
        env["ASTERNAV_LOG"] = log
        process = subprocess.Popen(
            [str(onboard_binary()), "-c", str(path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env=env,
        )
        runtime = Runtime(process, prefix, endpoint)
        started.append(runtime)
        return runtime

    yield start
    for runtime in started:
        if runtime.process.poll() is None:
            runtime.process.kill()
        stderr = runtime.process.stderr
        if stderr is not None and not stderr.closed:
            runtime.process.communicate()  # closes the pipe of one that exited on its own


def open_peer(
    connect: list[str], extra: dict[str, Any] | None = None, listen: list[str] | None = None
) -> Any:
    """A Zenoh peer with no scouting and (unless ``extra`` says) no admin space of its own."""
    config = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": "peer",
        "connect/endpoints": connect,
        "listen/endpoints": listen or [],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "adminspace/enabled": False,
    }
    for key, value in {**settings, **(extra or {})}.items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


@dataclass
class Recorder:
    """Every sample under a key expression, as ``(key, payload)``."""

    samples: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: Any) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))

    def received_keys(self) -> list[str]:
        with self.lock:
            return [key for key, _ in self.samples]


def wait_until(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def private_file(path: Path, contents: bytes) -> Path:
    path.write_bytes(contents)
    path.chmod(0o600)
    return path


# --- MAVLink 2 signing -----------------------------------------------------------------------


def test_a_signed_runtime_flies_with_an_autopilot_that_has_its_key(
    launch: Callable[..., Runtime], tmp_path: Path
) -> None:
    key = secrets.token_bytes(32)
    key_file = private_file(tmp_path / "mavlink.key", key.hex().encode() + b"\n")
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(
        f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2, signing_key=key
    ) as autopilot:
        runtime = launch(mavlink_port=port, mavlink={"signing_key_file": key_file})
        # The autopilot drops unsigned frames: these setpoints were signed with the key.
        wait_setpoints(autopilot, after=0.0, count=10, timeout_s=START_TIMEOUT_S, where=moving)
        stderr = runtime.stop().decode()
    assert "MAVLink 2 signing on" in stderr
    assert SIGNING_REFUSAL not in stderr


@pytest.mark.parametrize(
    ("autopilot_key", "reason"),
    [(None, "unsigned HEARTBEAT"), (bytes([0xEE] * 32), "signature does not match")],
    ids=["unsigned", "wrong-key"],
)
def test_an_autopilot_without_the_key_is_ignored_and_reported_once(
    launch: Callable[..., Runtime], tmp_path: Path, autopilot_key: bytes | None, reason: str
) -> None:
    key_file = private_file(tmp_path / "mavlink.key", secrets.token_bytes(32))
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(
        f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2, signing_key=autopilot_key
    ) as autopilot:
        runtime = launch(mavlink_port=port, mavlink={"signing_key_file": key_file})
        session = open_peer([runtime.endpoint])
        states = Recorder()
        session.declare_subscriber(f"{runtime.prefix}/state", states)
        try:

            def decoded() -> list[dict[str, Any]]:
                with states.lock:
                    return [json.loads(payload) for _, payload in states.samples]

            # Running for 3 s, with 15 heartbeats offered, and never hearing the autopilot.
            assert wait_until(
                lambda: any(state["uptime_s"] > 3.0 for state in decoded()), START_TIMEOUT_S
            ), "no state after 3 s of running"
            assert {state["autopilot_link"] for state in decoded()} == {"never_seen"}
        finally:
            session.close()
        assert autopilot.setpoints() == []
        if autopilot_key is None:
            # The link itself works: the unsigned autopilot hears the runtime's heartbeats.
            assert autopilot.companion_heartbeats()
        stderr = runtime.stop().decode()
    refusals = [line for line in stderr.splitlines() if SIGNING_REFUSAL in line]
    assert len(refusals) == 1, refusals
    assert reason in refusals[0]


def test_a_key_file_others_can_read_is_refused(tmp_path: Path) -> None:
    key_file = tmp_path / "mavlink.key"
    key_file.write_bytes(secrets.token_bytes(32))
    key_file.chmod(0o644)
    config = write_config(
        tmp_path / "onboard.toml",
        {"perception": {"model": MODEL}, "mavlink": {"signing_key_file": key_file}},
    )
    result = subprocess.run(
        [str(onboard_binary()), "-c", str(config), "--check"],
        capture_output=True,
        text=True,
        env=runtime_env(),
        timeout=START_TIMEOUT_S,
    )
    assert result.returncode == 1
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("asternav-onboard: error: ")
    for part in ("mavlink.signing_key_file", str(key_file), "mode 644"):
        assert part in last, last


# --- Zenoh over TLS ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Certificates:
    ca: Path
    server: tuple[Path, Path]
    client: tuple[Path, Path]
    other_ca: Path


def openssl(*args: str | Path) -> None:
    subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True, timeout=60)


def make_ca(folder: Path, name: str) -> tuple[Path, Path]:
    cert, key = folder / f"{name}.pem", folder / f"{name}.key"
    openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", key, "-out", cert, "-days", "2", "-subj", f"/CN={name}",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )  # fmt: skip
    return cert, key


def make_leaf(folder: Path, name: str, ca: tuple[Path, Path]) -> tuple[Path, Path]:
    cert, key, request = folder / f"{name}.pem", folder / f"{name}.key", folder / f"{name}.csr"
    extensions = folder / f"{name}.ext"
    extensions.write_text(
        "basicConstraints=CA:FALSE\n"
        "keyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    openssl(
        "req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", key, "-out", request, "-subj", f"/CN={name}",
    )  # fmt: skip
    openssl(
        "x509", "-req", "-in", request, "-CA", ca[0], "-CAkey", ca[1], "-CAcreateserial",
        "-out", cert, "-days", "2", "-extfile", extensions,
    )  # fmt: skip
    key.chmod(0o600)
    return cert, key


@pytest.fixture
def certificates(tmp_path: Path) -> Certificates:
    if shutil.which("openssl") is None:
        pytest.fail("the openssl CLI is needed to make the test certificates")
    folder = tmp_path / "tls"
    folder.mkdir()
    ca = make_ca(folder, "fleet-ca")
    return Certificates(
        ca=ca[0],
        server=make_leaf(folder, "drone", ca),
        client=make_leaf(folder, "ground", ca),
        other_ca=make_ca(folder, "other-ca")[0],
    )


def tls_client(ca: Path, certificate: tuple[Path, Path] | None = None) -> dict[str, Any]:
    settings: dict[str, Any] = {"transport/link/tls/root_ca_certificate": str(ca)}
    if certificate is not None:
        settings |= {
            "transport/link/tls/enable_mtls": True,
            "transport/link/tls/connect_certificate": str(certificate[0]),
            "transport/link/tls/connect_private_key": str(certificate[1]),
        }
    return settings


def runtime_tls(certificates: Certificates, mutual: bool) -> dict[str, Any]:
    return {
        "tls_root_ca_certificate": certificates.ca,
        "tls_certificate": certificates.server[0],
        "tls_private_key": certificates.server[1],
        "tls_mutual": mutual,
    }


def only_the_trusted_get_stats(
    runtime: Runtime, clients: dict[str, tuple[str, dict[str, Any]]], trusted: str
) -> None:
    """Opens every client at once; the trusted one must get stats, the others nothing."""
    recorders = {name: Recorder() for name in clients}
    sessions = []
    try:
        for name, (endpoint, settings) in clients.items():
            session = open_peer([endpoint], settings)
            sessions.append(session)
            session.declare_subscriber(f"{runtime.prefix}/**", recorders[name])
        stats_key = f"{runtime.prefix}/stats"
        assert wait_until(
            lambda: recorders[trusted].received_keys().count(stats_key) >= 2, START_TIMEOUT_S
        ), f"the trusted client got no stats over {runtime.endpoint}"
        time.sleep(1.0)  # the others had as long, and longer, to connect
        for name, recorder in recorders.items():
            if name != trusted:
                assert recorder.received_keys() == [], f"{name} received telemetry"
    finally:
        for session in sessions:
            session.close()


def test_telemetry_over_tls_reaches_only_clients_that_trust_the_ca(
    launch: Callable[..., Runtime], certificates: Certificates
) -> None:
    runtime = launch(
        mavlink_port=free_port(socket.SOCK_DGRAM),
        scheme="tls",
        telemetry=runtime_tls(certificates, mutual=False),
    )
    plain_tcp = runtime.endpoint.replace("tls/", "tcp/")
    only_the_trusted_get_stats(
        runtime,
        {
            "ca": (runtime.endpoint, tls_client(certificates.ca)),
            "plain tcp": (plain_tcp, {}),
            "other ca": (runtime.endpoint, tls_client(certificates.other_ca)),
        },
        trusted="ca",
    )
    runtime.stop()


def test_mutual_tls_turns_away_clients_without_a_certificate(
    launch: Callable[..., Runtime], certificates: Certificates
) -> None:
    runtime = launch(
        mavlink_port=free_port(socket.SOCK_DGRAM),
        scheme="tls",
        telemetry=runtime_tls(certificates, mutual=True),
    )
    only_the_trusted_get_stats(
        runtime,
        {
            "certificate": (runtime.endpoint, tls_client(certificates.ca, certificates.client)),
            "no certificate": (runtime.endpoint, tls_client(certificates.ca)),
        },
        trusted="certificate",
    )
    runtime.stop()


def documented_router_config(router: tuple[Path, Path], ca: Path, port: int) -> Any:
    """The router config of docs/security.md, on a loopback port with the test's files."""
    text = (REPO / "docs" / "security.md").read_text()
    block = text.split("```json5\n", 1)[1].split("```", 1)[0]
    config = zenoh.Config.from_json5(block)
    for key, value in {
        "listen/endpoints": [f"tls/127.0.0.1:{port}"],
        "transport/link/tls/root_ca_certificate": str(ca),
        "transport/link/tls/listen_certificate": str(router[0]),
        "transport/link/tls/listen_private_key": str(router[1]),
    }.items():
        config.insert_json5(key, json.dumps(value))
    return config


def test_the_documented_router_acl_confines_each_certificate(
    launch: Callable[..., Runtime], certificates: Certificates
) -> None:
    folder = certificates.ca.parent
    ca = (certificates.ca, folder / "fleet-ca.key")
    leaf = {name: make_leaf(folder, name, ca) for name in ("router", "drone7", "drone8")}
    ground_certificate = make_leaf(folder, "ground-station", ca)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    router = zenoh.open(documented_router_config(leaf["router"], certificates.ca, port))
    sessions = [router]
    try:
        # Ground stations connect as clients (peers would need gossip to reach each other).
        ground = tls_client(certificates.ca, ground_certificate) | {"mode": "client"}
        watcher = Recorder()
        sessions.append(open_peer([endpoint], ground))
        sessions[-1].declare_subscriber("fleet/**", watcher)
        # The runtime flies as drone7, in peer mode, under its own prefix.
        runtime = launch(
            mavlink_port=free_port(socket.SOCK_DGRAM),
            telemetry={
                "prefix": "fleet/drone7",
                "listen": [],
                "connect": [endpoint],
                "tls_root_ca_certificate": certificates.ca,
                "tls_certificate": leaf["drone7"][0],
                "tls_private_key": leaf["drone7"][1],
                "tls_mutual": True,
            },
        )
        # Off-limits puts: drone8 posing as drone7, drone7 outside its prefix, and a ground
        # station trying to publish at all.
        offenders = [
            (leaf["drone8"], "fleet/drone7/spoofed"),
            (leaf["drone7"], "fleet/drone8/stats"),
            (ground_certificate, "fleet/drone7/command"),
        ]
        publishers = []
        for certificate, key in offenders:
            session = open_peer([endpoint], tls_client(certificates.ca, certificate))
            sessions.append(session)
            publishers.append(session.declare_publisher(key))

        def stats_seen() -> bool:
            for publisher in publishers:
                publisher.put(b"should not arrive")
            return watcher.received_keys().count("fleet/drone7/stats") >= 2

        assert wait_until(stats_seen, START_TIMEOUT_S), "drone7's stats never reached ground"
        time.sleep(1.0)
        received = set(watcher.received_keys())
        assert {f"fleet/drone7/{topic}" for topic in ("stats", "state")} <= received
        assert all(key.startswith("fleet/drone7/") for key in received), received
        assert not received & {key for _, key in offenders}, received
        runtime.stop()
    finally:
        for session in reversed(sessions):
            session.close()


# --- Publish-only -----------------------------------------------------------------------------


def test_the_runtime_declares_nothing_to_receive_but_the_camera_key(
    launch: Callable[..., Runtime],
) -> None:
    # A control peer with a queryable and its admin space on shows that the probe's gets do
    # reach a remote peer's queryables and admin space, so silence from the runtime means none.
    control_port = free_port()
    control = open_peer([], {"adminspace/enabled": True}, listen=[f"tcp/127.0.0.1:{control_port}"])
    control.declare_queryable("control/query", lambda query: query.reply("control/query", b""))
    control_zid = str(control.zid())
    try:
        for camera_key in (None, "sim/camera"):
            camera = "synthetic" if camera_key is None else f"zenoh:{camera_key}"
            runtime = launch(mavlink_port=free_port(socket.SOCK_DGRAM), camera={"source": camera})
            probe = open_peer([runtime.endpoint, f"tcp/127.0.0.1:{control_port}"])
            try:
                check_declarations(probe, runtime.prefix, camera_key, control_zid)
            finally:
                probe.close()
            runtime.stop()
    finally:
        control.close()


def check_declarations(probe: Any, prefix: str, camera_key: str | None, control_zid: str) -> None:
    stats = Recorder()
    subscriber = probe.declare_subscriber(f"{prefix}/stats", stats)
    assert wait_until(lambda: bool(stats.received_keys()), START_TIMEOUT_S), "no stats"
    # The runtime is up; the probe's own subscriber would match its publishers below.
    subscriber.undeclare()

    def matches(key: str) -> bool:
        publisher = probe.declare_publisher(key)
        try:
            # Declarations travel asynchronously; a match shows up within a second here.
            return wait_until(lambda: publisher.matching_status.matching, 1.5)
        finally:
            publisher.undeclare()

    if camera_key is None:
        assert not matches("**"), "the runtime subscribes to something"
    else:
        assert matches(camera_key), "the probe does not see the camera's subscriber"
        for other in ("sim/other", f"{camera_key}/more", f"{prefix}/**", "cmd/**"):
            assert not matches(other), f"the runtime also subscribes to {other}"
    replies = [reply.ok for reply in probe.get("**", timeout=1.0) if reply.ok is not None]
    assert [str(sample.key_expr) for sample in replies] == ["control/query"]
    admin = [str(r.ok.key_expr) for r in probe.get("@/**", timeout=1.0) if r.ok is not None]
    assert admin, "the control peer's admin space did not answer"
    # Answers come from the control peer and the probe itself, never from the runtime.
    [runtime_zid] = {str(zid) for zid in probe.info.peers_zid()} - {control_zid}
    answering = {key.split("/")[1] for key in admin}
    assert control_zid in answering
    assert runtime_zid not in answering, admin
    assert list(probe.liveliness().get("**", timeout=1.0)) == []


# --- No secrets in logs or telemetry ----------------------------------------------------------


def forbidden_forms(secret: bytes) -> list[bytes]:
    """How a secret could leak: raw, hex either case, base64, or a Rust/Python byte list."""
    as_list = ", ".join(str(b) for b in secret)
    return [
        secret,
        secret.hex().encode(),
        secret.hex().upper().encode(),
        base64.b64encode(secret),
        as_list.encode(),
    ]


def pem_body(path: Path) -> bytes:
    lines = path.read_text().splitlines()
    return base64.b64decode("".join(line for line in lines if not line.startswith("-----")))


def test_no_key_appears_in_debug_logs_or_in_telemetry(
    launch: Callable[..., Runtime], certificates: Certificates, tmp_path: Path
) -> None:
    signing_key = secrets.token_bytes(32)
    key_file = private_file(tmp_path / "mavlink.key", signing_key.hex().encode())
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(
        f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2, signing_key=signing_key
    ) as autopilot:
        runtime = launch(
            mavlink_port=port,
            scheme="tls",
            log="debug",
            mavlink={"signing_key_file": key_file},
            telemetry=runtime_tls(certificates, mutual=False),
        )
        session = open_peer([runtime.endpoint], tls_client(certificates.ca))
        telemetry = Recorder()
        session.declare_subscriber(f"{runtime.prefix}/**", telemetry)
        try:
            wait_setpoints(autopilot, after=0.0, count=20, timeout_s=START_TIMEOUT_S, where=moving)
            topics = {"depth", "cmd", "state", "stats"}
            assert wait_until(
                lambda: topics <= {key.rsplit("/", 1)[-1] for key in telemetry.received_keys()},
                10.0,
            ), telemetry.received_keys()
        finally:
            session.close()
        stderr = runtime.stop()
    # The logs are the debug ones, and they do talk about the key file, by name only.
    assert b"DEBUG" in stderr
    assert str(key_file).encode() in stderr
    tls_key = pem_body(certificates.server[1])
    tls_key_pem = certificates.server[1].read_bytes()
    pem_lines = [line for line in tls_key_pem.splitlines() if not line.startswith(b"-----")]
    for name, forms in (
        ("signing key", forbidden_forms(signing_key)),
        ("TLS private key", forbidden_forms(tls_key) + pem_lines),
    ):
        for form in forms:
            assert form not in stderr, f"the {name} is in the log"
            leaked = [key for key, payload in telemetry.samples if form in payload]
            assert not leaked, f"the {name} is in telemetry {leaked}"
