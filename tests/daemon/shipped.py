"""mosquitto started from the shipped files, laid out as Debian's mosquitto 2.0 package has it.

The packaged /etc/mosquitto/mosquitto.conf (pid file, persistence, a log file, then
`include_dir conf.d`) with `systemd/mosquitto/companiond.conf` in conf.d and the shipped
ACL. Only what cannot be used here is changed, each change one exact line: the paths under
/etc/mosquitto/ point into the test's directory, and the two listeners move to free ports
on 127.0.0.1 (`listener 1883 127.0.0.1`, `listener 8883`). A self-signed CA and server
certificate (openssl) stand in for /etc/mosquitto/certs/.
"""

from __future__ import annotations

import getpass
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from tests.daemon.broker import ACL, MOSQUITTO_PASSWD, REPO, Broker
from tests.support.net import free_tcp_port

CONF = REPO / "systemd" / "mosquitto" / "companiond.conf"
LOCAL_LISTENER = "listener 1883 127.0.0.1"
TLS_LISTENER = "listener 8883"
# Options that belong to a listener (mosquitto 2.0, mosquitto.conf(5) "Listeners"): before
# the first `listener` line mosquitto applies them to an implicit listener on 0.0.0.0:1883.
LISTENER_OPTIONS = frozenset(
    {
        "bind_address", "bind_interface", "http_dir", "max_connections", "max_qos",
        "max_topic_alias", "mount_point", "protocol", "socket_domain",
        "use_username_as_clientid", "cafile", "capath", "certfile", "keyfile", "ciphers",
        "ciphers_tls1.3", "crlfile", "dhparamfile", "require_certificate",
        "use_identity_as_username", "use_subject_as_username", "tls_version", "tls_engine",
        "tls_keyform", "psk_hint", "tls_engine_kpass_sha1", "websockets_log_level",
        "websockets_headers_size", "port",
    }
)  # fmt: skip


def config_lines(text: str) -> list[str]:
    """The config's lines without comments and blank lines."""
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]


def listeners(text: str) -> list[tuple[str, set[str]]]:
    """Each `listener` line and the options that follow it (up to the next listener)."""
    out: list[tuple[str, set[str]]] = []
    for line in config_lines(text):
        if line.startswith("listener "):
            out.append((line, set()))
        elif out:
            out[-1][1].add(line.split()[0])
    return out


def before_first_listener(text: str) -> list[str]:
    """The listener options given before the first `listener` line (each a hidden listener)."""
    found = []
    for line in config_lines(text):
        if line.startswith("listener "):
            break
        if line.split()[0] in LISTENER_OPTIONS:
            found.append(line)
    return found


def _pki(workdir: Path) -> Path:
    certs = workdir / "certs"
    certs.mkdir(exist_ok=True)

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    ca, ca_key = str(certs / "ca.crt"), str(certs / "ca.key")
    key, csr = str(certs / "server.key"), str(certs / "server.csr")
    days = ["-days", "2"]
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", *days, "-keyout", ca_key,
            "-out", ca, "-subj", "/CN=test-ca")  # fmt: skip
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr,
            "-subj", "/CN=localhost")  # fmt: skip
    openssl("x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", *days,
            "-out", str(certs / "server.crt"))  # fmt: skip
    return certs


@dataclass
class ShippedBroker(Broker):
    """The shipped companiond.conf and ACL (see the module docstring); `port` is the local
    listener's, `tls_port` the shore listener's."""

    tls_port: int = field(default_factory=free_tcp_port)
    acl_text: str = field(default_factory=lambda: ACL.read_text(encoding="utf-8"))

    def _write_config(self) -> Path:
        etc = self.workdir / "etc"
        (etc / "conf.d").mkdir(parents=True, exist_ok=True)
        if not (self.workdir / "certs").exists():
            _pki(self.workdir)
        pw = etc / "companiond.passwd"
        pw.unlink(missing_ok=True)
        for user, password in self.users.items():
            args = [MOSQUITTO_PASSWD, "-b"] + ([] if pw.exists() else ["-c"])
            subprocess.run([*args, str(pw), user, password], check=True, timeout=10)
        (etc / "companiond.acl").write_text(self.acl_text, encoding="utf-8")
        text = CONF.read_text(encoding="utf-8")
        # Never started so: mosquitto would listen on 0.0.0.0:1883 (tests bind loopback only).
        hidden = before_first_listener(text)
        assert not hidden, f"{hidden} before the first listener opens 0.0.0.0:1883"
        for old, new in (
            (LOCAL_LISTENER, f"listener {self.port} 127.0.0.1"),
            (TLS_LISTENER, f"listener {self.tls_port} 127.0.0.1"),
        ):
            pattern = re.compile(rf"^{re.escape(old)}$", re.MULTILINE)
            text, n = pattern.subn(new, text)
            assert n == 1, f"the shipped config no longer has the line {old!r}"
        text = text.replace("/etc/mosquitto/certs/", f"{self.workdir / 'certs'}/")
        text = text.replace("/etc/mosquitto/", f"{etc}/")
        (etc / "conf.d" / "companiond.conf").write_text(text, encoding="utf-8")
        # Debian's packaged mosquitto.conf, its paths moved here; `user`: as root mosquitto
        # would switch to its own user and could not read the test's files.
        main = etc / "mosquitto.conf"
        main.write_text(
            f"pid_file {self.workdir / 'mosquitto.pid'}\n"
            "persistence true\n"
            f"persistence_location {self.workdir}/\n"
            f"log_dest file {self.workdir / 'broker.log'}\n"
            f"user {getpass.getuser()}\n"
            f"include_dir {etc / 'conf.d'}\n",
            encoding="utf-8",
        )
        return main

    @property
    def log(self) -> str:
        """What mosquitto logged so far."""
        path = self.workdir / "broker.log"
        return path.read_text(encoding="utf-8", errors="replace") if path.exists() else ""
