"""Write a secure Zenoh setup for one run: TLS, a user and password per process, and access control.

    .venv/bin/python deploy/secure.py OUT --learners N --host 127.0.0.1 [--host my.machine.example ...]

OUT then holds one Zenoh config per role (replay.json5, chief.json5, learner0.json5 ... learner<N-1>.json5,
watch.json5), the certificate authority (ca.pem; its key ca.key), the router's certificate and key for the
given hosts, and users.txt (every user's password, read by the router only). Give every process the folder,
with a tls endpoint on a host the certificate names:

    deploy/local.sh --zenoh-config OUT --endpoint tls/127.0.0.1:7447

On other machines copy OUT/ca.pem and that machine's learner<i>.json5 only (docs/security.md ("Security")); the
paths inside the files are absolute, so edit them there or keep the same layout.

What the router's access control allows (everything else is denied):
- every user: subscribing, querying and liveliness queries anywhere under ipe/, and receiving anything;
- the chief: publishing, answering queries and holding tokens under ipe/<run>/chief/ and alive/chief/;
- learner i: the same under ipe/<run>/learner/i/, transitions/i and alive/learner/i (and drl/ for learner 0);
- the watcher: nothing but listening.
The replay server is the router itself and is not subject to its own rules.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import secrets
import subprocess
import sys
from pathlib import Path

LISTEN = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
SPEAK = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
EVERY = sorted(set(LISTEN + SPEAK))


def _openssl(*args: str) -> None:
    try:
        subprocess.run(["openssl", *args], check=True, capture_output=True, text=True)
    except FileNotFoundError:
        sys.exit("error: deploy/secure.py needs the openssl command")
    except subprocess.CalledProcessError as exc:
        sys.exit(f"error: openssl {' '.join(args[:2])} failed: {exc.stderr.strip()}")


def certificates(out: Path, hosts: list[str]) -> None:
    """A CA and the router's certificate for `hosts` (EC P-256; rustls wants SANs and a CA:TRUE root)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", str(out / "ca.key"), "-out", str(out / "ca.pem"), "-days", "3650",
             "-subj", "/CN=ipe run CA", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    _openssl("req", *ec, "-keyout", str(out / "router.key"), "-out", str(out / "router.csr"), "-subj", "/CN=ipe router")
    sans = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            sans.append(f"IP:{h}")
        except ValueError:
            sans.append(f"DNS:{h}")
    ext = out / "router.ext"
    ext.write_text(f"subjectAltName={','.join(sans)}\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", str(out / "router.csr"), "-CA", str(out / "ca.pem"), "-CAkey", str(out / "ca.key"),
             "-CAcreateserial", "-out", str(out / "router.pem"), "-days", "825", "-extfile", str(ext))
    for f in ("router.csr", "router.ext", "ca.srl"):
        (out / f).unlink(missing_ok=True)
    for f in ("ca.key", "router.key"):
        (out / f).chmod(0o600)


def access_control(learners: int) -> dict:
    rules = [
        {"id": "listen", "permission": "allow", "flows": ["ingress"], "messages": LISTEN, "key_exprs": ["ipe/**"]},
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": EVERY, "key_exprs": ["ipe/**"]},
        {"id": "chief", "permission": "allow", "flows": ["ingress"], "messages": SPEAK,
         "key_exprs": ["ipe/*/chief/**", "ipe/*/alive/chief/**"]},
    ]
    subjects = [{"id": "everyone", "usernames": ["chief", "watch", *[f"learner{i}" for i in range(learners)]]},
                {"id": "chief", "usernames": ["chief"]}]
    policies = [{"id": "everyone", "rules": ["listen", "receive"], "subjects": ["everyone"]},
                {"id": "chief", "rules": ["chief"], "subjects": ["chief"]}]
    for i in range(learners):
        keys = [f"ipe/*/learner/{i}/**", f"ipe/*/transitions/{i}", f"ipe/*/alive/learner/{i}"]
        if i == 0:
            keys.append("ipe/*/drl/**")  # --method drl: learner 0 publishes its policy for the actors
        rules.append({"id": f"learner{i}", "permission": "allow", "flows": ["ingress"], "messages": SPEAK,
                      "key_exprs": keys})
        subjects.append({"id": f"learner{i}", "usernames": [f"learner{i}"]})
        policies.append({"id": f"learner{i}", "rules": [f"learner{i}"], "subjects": [f"learner{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def write(out: Path, learners: int, hosts: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    out = out.resolve()
    certificates(out, hosts)
    users = {u: secrets.token_urlsafe(18) for u in ["chief", "watch", *[f"learner{i}" for i in range(learners)]]}
    (out / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    (out / "users.txt").chmod(0o600)
    router = {
        "transport": {"link": {"tls": {"listen_certificate": str(out / "router.pem"),
                                       "listen_private_key": str(out / "router.key")}},
                      "auth": {"usrpwd": {"dictionary_file": str(out / "users.txt")}}},
        "access_control": access_control(learners),
    }
    (out / "replay.json5").write_text(json.dumps(router, indent=2) + "\n")
    for user, password in users.items():
        client = {"transport": {"link": {"tls": {"root_ca_certificate": str(out / "ca.pem")}},
                                "auth": {"usrpwd": {"user": user, "password": password}}}}
        path = out / f"{user}.json5"
        path.write_text(json.dumps(client, indent=2) + "\n")
        path.chmod(0o600)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="the folder to write (created)")
    ap.add_argument("--learners", type=int, required=True, help="learner identities to make (learner0 ...)")
    ap.add_argument("--host", action="append", required=True,
                    help="a name or address the router is reached at (its certificate names each)")
    args = ap.parse_args(argv)
    if args.learners < 1:
        ap.error("--learners must be >= 1")
    write(args.out, args.learners, args.host)
    print(f"wrote {args.out}: give every process --zenoh-config {args.out} and a tls/ endpoint on "
          f"{' or '.join(args.host)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
