"""The Zenoh surface, locked down through the config's `zenoh:` section alone: TLS with mutual authentication
and zenoh's access control. A real daemon on 127.0.0.1 (scouting off); certificates made with openssl."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from robotd.loopback import SCOUTING_OFF
from tests.e2e.zenoh_helpers import free_port

pytestmark = [pytest.mark.e2e, pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")]


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A fleet CA with the robot's, a laptop's and a visitor's certificates; an intruder's from another CA."""
    d = tmp_path_factory.mktemp("pki")
    for ca in ("fleet-ca", "other-ca"):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem",
                 "-days", "2", "-subj", f"/CN={ca}", cwd=d)  # fmt: skip
    ext = d / "leaf.ext"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth,clientAuth\n"
                   "basicConstraints=CA:FALSE\n")  # fmt: skip
    for name, ca in (("robot", "fleet-ca"), ("laptop", "fleet-ca"), ("visitor", "fleet-ca"), ("intruder", "other-ca")):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)  # fmt: skip
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", str(ext), cwd=d)  # fmt: skip
    return d


def robot_zenoh(pki: Path, port: int) -> dict:
    """What an operator puts under `zenoh:` (README, "A safe Zenoh surface")."""
    acl = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [
            {"id": "publish", "permission": "allow", "flows": ["egress"], "key_exprs": ["robotd/**"],
             "messages": ["put", "reply", "liveliness_token"]},
            {"id": "be-read", "permission": "allow", "flows": ["ingress"], "key_exprs": ["robotd/**"],
             "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]},
        ],
        "subjects": [{"id": "fleet laptops", "cert_common_names": ["laptop"]}],
        "policies": [{"rules": ["publish", "be-read"], "subjects": ["fleet laptops"]}],
    }
    tls = {"root_ca_certificate": str(pki / "fleet-ca.pem"), "listen_private_key": str(pki / "robot.key"),
           "listen_certificate": str(pki / "robot.pem"), "enable_mtls": True}  # fmt: skip
    return {"mode": "peer", "listen": {"endpoints": [f"tls/localhost:{port}"]}, "scouting": SCOUTING_OFF,
            "transport": {"link": {"tls": tls}}, "access_control": acl}  # fmt: skip


def client(pki: Path, port: int, name: str | None, ca: str = "fleet-ca") -> dict:
    tls: dict = {"root_ca_certificate": str(pki / f"{ca}.pem")}
    if name is not None:
        tls.update(enable_mtls=True, connect_private_key=str(pki / f"{name}.key"),
                   connect_certificate=str(pki / f"{name}.pem"))  # fmt: skip
    return {"mode": "client", "connect": {"endpoints": [f"tls/localhost:{port}"]}, "scouting": SCOUTING_OFF,
            "transport": {"link": {"tls": tls}}}  # fmt: skip


def test_only_a_peer_with_the_fleets_client_certificate_receives_anything(pki, short_drive, tmp_path):
    port = free_port()
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "sec", "encoder": {"driver": "replay"}, "control": {"socket": None},
                                   "camera": {"replay_loops": 4}, "zenoh": robot_zenoh(pki, port)}))  # fmt: skip
    cmd = [sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(short_drive)]
    daemon = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: dict[str, int] = {}
    refused: dict[str, str] = {}
    sessions = []
    lock = threading.Lock()
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the daemon's TLS listener is up once the laptop gets in
            try:
                laptop = zenoh.open(zenoh.Config.from_json5(json.dumps(client(pki, port, "laptop"))))
                break
            except Exception:
                time.sleep(0.2)
        else:
            pytest.fail("the laptop could not connect: " + daemon.stderr.read() if daemon.poll() is not None else "")
        sessions.append(laptop)
        for who, name, ca in (("laptop", None, None), ("visitor", "visitor", "fleet-ca"),
                              ("intruder", "intruder", "other-ca"), ("no certificate", None, "fleet-ca")):  # fmt: skip
            got[who] = 0
            if who == "laptop":
                s = laptop
            else:
                try:
                    s = zenoh.open(zenoh.Config.from_json5(json.dumps(client(pki, port, name, ca))))
                except Exception as e:  # refused at the TLS handshake
                    refused[who] = str(e)
                    continue
                sessions.append(s)

            def count(_sample, who=who) -> None:
                with lock:
                    got[who] += 1

            s.declare_subscriber("robotd/**", count)
        time.sleep(3.0)  # a few hundred poses go out meanwhile
        status = {who: len(list(s.get("robotd/sec/status", timeout=3.0))) for who, s in
                  (("laptop", laptop), *((("visitor", sessions[1]),) if len(sessions) > 1 else ()))}  # fmt: skip
    finally:
        for s in sessions:
            s.close()
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(timeout=20)
    assert got["laptop"] > 100 and status["laptop"] == 1  # the fleet's laptop: poses, health, status
    assert got["visitor"] == 0 and status.get("visitor", 0) == 0  # right CA, not allowed by access control
    assert set(refused) == {"intruder", "no certificate"}  # no certificate of the fleet: no connection at all
    assert got["intruder"] == got["no certificate"] == 0
