"""A locked-down Zenoh network for the loop: a private CA, mutual TLS, and access control by certificate name.

    python -m tracker.transport.zenoh_secure --out calib/zenoh [--host 127.0.0.1] [--days 365]

writes, with `openssl` (apt `openssl`):
  ca.pem, ca.key                       the private certificate authority (keep ca.key offline)
  ROLE.pem, ROLE.key                   a certificate per role, CN = ROLE, SAN = the host
  ROLE.json5                           the Zenoh configuration of each role
for the roles `tracker`, `controller`, `twin` and `operator`. Every link is TLS with
certificates on both sides (mTLS): a peer without a certificate from this CA cannot connect.
Every process enforces, on what it receives (ingress), which identity may publish what:

  tracker     rt/head/height, rt/head/pose (and rt/head/height/**, rt/head/pose/**)
  controller  rt/valve/**, rt/head/fault, rt/head/beam_hold, rt/controller/state
  twin        rt/twin/state
  operator    rt/head/setpoint, rt/head/reference/capture

Anything else is denied (default_permission deny); any known identity may subscribe.
Use: `tracker --source ... --zenoh-config calib/zenoh/tracker.json5`, `tracker twin
--zenoh-config calib/zenoh/twin.json5`, `tracker controller ... --zenoh-config
calib/zenoh/controller.json5`; an operator's program opens `operator.json5`. The endpoints
(tracker listens on tls/HOST:7447, the twin on tls/HOST:7448, the others connect to both;
the tracker connects to the twin, for `--source sim`) are in the files; edit them for other hosts, and give each certificate the host it runs on
(`--host`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROLES = ("tracker", "controller", "twin", "operator")

# role -> the keys it alone may publish
PUBLISHES = {
    "tracker": ["rt/head/height", "rt/head/height/**", "rt/head/pose", "rt/head/pose/**"],
    "controller": ["rt/valve/**", "rt/head/fault", "rt/head/beam_hold", "rt/controller/state"],
    "twin": ["rt/twin/state"],
    "operator": ["rt/head/setpoint", "rt/head/reference/capture"],
}
TRACKER_PORT, TWIN_PORT = 7447, 7448


def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise SystemExit("zenoh_secure: error: openssl not found (apt install openssl)")
    r = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"zenoh_secure: error: openssl {args[0]} failed: "
                         f"{r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")


def make_certificates(out: Path, host: str = "127.0.0.1", days: int = 365,
                      roles: tuple[str, ...] = ROLES, ca: bool = True) -> None:
    """A CA (unless `ca` is False and ca.pem/ca.key exist) and a certificate per role in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    if ca or not (out / "ca.pem").exists():
        _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", "ca.key", "-out", "ca.pem", "-days", str(days), "-subj", "/CN=tracker-ca",
                 "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign",
                 cwd=out)
    san = f"IP:{host}" if host.replace(".", "").isdigit() or ":" in host else f"DNS:{host}"
    if san != "DNS:localhost":
        san += ",DNS:localhost"
    with tempfile.TemporaryDirectory() as tmp:
        ext = Path(tmp) / "ext.cnf"
        ext.write_text(f"subjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth\n"
                       "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyAgreement\n")
        for role in roles:
            _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                     "-keyout", f"{role}.key", "-out", f"{role}.csr", "-subj", f"/CN={role}", cwd=out)
            _openssl("x509", "-req", "-in", f"{role}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                     "-CAcreateserial", "-out", f"{role}.pem", "-days", str(days), "-extfile", str(ext),
                     cwd=out)
            (out / f"{role}.csr").unlink()
    for key in out.glob("*.key"):
        key.chmod(0o600)


def access_control(known: tuple[str, ...] = ROLES) -> dict:
    """The `access_control` block every role's configuration carries (Zenoh 1.x format)."""
    rules = [{"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": ["declare_subscriber"], "key_exprs": ["rt/**"]},
             {"id": "send-to-known", "permission": "allow", "flows": ["egress"],
              "messages": ["put", "delete"], "key_exprs": ["rt/**"]}]
    policies = [{"rules": ["subscribe", "send-to-known"], "subjects": [f"any-{r}" for r in known]}]
    subjects = [{"id": f"any-{r}", "cert_common_names": [r]} for r in known]
    for role, keys in PUBLISHES.items():
        rules.append({"id": f"publish-{role}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": keys})
        policies.append({"rules": [f"publish-{role}"], "subjects": [f"any-{role}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def role_config(role: str, folder: Path, host: str = "127.0.0.1", tracker_port: int = TRACKER_PORT,
                twin_port: int = TWIN_PORT) -> dict:
    """One role's Zenoh configuration: peer, no multicast, mTLS with its certificate, the ACL."""
    tracker_ep, twin_ep = f"tls/{host}:{tracker_port}", f"tls/{host}:{twin_port}"
    listen = {"tracker": [tracker_ep], "twin": [twin_ep]}.get(role, [f"tls/{host}:0"])
    # the tracker connects to the twin for `--source sim` (its own session, which takes these
    # endpoints); with a camera nobody listens there and Zenoh just keeps retrying, quietly
    connect = {"tracker": [twin_ep], "twin": [tracker_ep]}.get(role, [tracker_ep, twin_ep])
    f = folder.resolve()
    return {
        "mode": "peer",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect,
                    "retry": {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": {
            "tx": {"queue": {"size": {"data": 16},
                             "congestion_control": {"drop": {"wait_before_drop": 10000}}}},
            "tls": {
            "root_ca_certificate": str(f / "ca.pem"),
            "listen_private_key": str(f / f"{role}.key"), "listen_certificate": str(f / f"{role}.pem"),
            "connect_private_key": str(f / f"{role}.key"), "connect_certificate": str(f / f"{role}.pem"),
            "enable_mtls": True, "verify_name_on_connect": True}}},
        "access_control": access_control(),
    }


def write_configs(out: Path, host: str = "127.0.0.1", tracker_port: int = TRACKER_PORT,
                  twin_port: int = TWIN_PORT, roles: tuple[str, ...] = ROLES) -> dict[str, Path]:
    """ROLE.json5 for each role in `out` (certificates expected beside them); the paths."""
    paths = {}
    for role in roles:
        p = out / f"{role}.json5"
        cfg = role_config(role if role in ROLES else "operator", out, host, tracker_port, twin_port)
        if role not in ROLES:   # another identity (tests: an intruder) with its own certificate
            tls = cfg["transport"]["link"]["tls"]
            for k in ("listen_private_key", "connect_private_key"):
                tls[k] = str((out / f"{role}.key").resolve())
            for k in ("listen_certificate", "connect_certificate"):
                tls[k] = str((out / f"{role}.pem").resolve())
        p.write_text("// written by python -m tracker.transport.zenoh_secure\n"
                     + json.dumps(cfg, indent=2) + "\n")
        paths[role] = p
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tracker.transport.zenoh_secure",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the CA, certificates and configurations")
    ap.add_argument("--host", default="127.0.0.1", help="host the processes run on (default 127.0.0.1)")
    ap.add_argument("--days", type=int, default=365, help="certificate lifetime (default 365)")
    ap.add_argument("--tracker-port", type=int, default=TRACKER_PORT)
    ap.add_argument("--twin-port", type=int, default=TWIN_PORT)
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists() and any(out.glob("ca.key")):
        print(f"zenoh_secure: error: {out} already holds a CA; remove it or choose another --out",
              file=sys.stderr)
        return 2
    make_certificates(out, a.host, a.days)
    for role, p in write_configs(out, a.host, a.tracker_port, a.twin_port).items():
        print(f"{role:10} {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
