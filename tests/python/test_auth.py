"""The Python client against semmapd with TLS and tokens: certificates made with the `openssl`
command at run time, a token file of SHA-256 hashes, the real semmapd on a free loopback port.
Each of the four kinds of call (unary, server-, client- and bidi-streaming) carries the token."""

import hashlib
import os
import shutil
import subprocess
import tempfile
import unittest

import numpy as np

import semmap
from scene import SENSOR, street_scene
from server_process import ServerProcess

TOKENS = {  # name: (scope, maps, token)
    "reader": ("read", "*", "py-reader-token"),
    "writer": ("write", "field-*", "py-writer-token"),
    "root": ("admin", "*", "py-root-token"),
}


def token(name):
    return TOKENS[name][2]


def openssl(cwd, *args):
    out = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    if out.returncode != 0:
        raise AssertionError(f"openssl {' '.join(args)} failed: {out.stderr}")


def make_pki(d):
    """A CA, a server certificate for 127.0.0.1/localhost and a client certificate (EC P-256)."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    openssl(d, "req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
            "-subj", "/CN=semmap test ca", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    leaves = {"server": ("localhost", "subjectAltName=IP:127.0.0.1,DNS:localhost\n"
                                      "extendedKeyUsage=serverAuth\n"),
              "client": ("py-robot", "extendedKeyUsage=clientAuth\n")}
    for serial, (name, (cn, ext)) in enumerate(leaves.items(), start=2):
        with open(os.path.join(d, name + ".ext"), "w", encoding="ascii") as f:
            f.write("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n" + ext)
        openssl(d, "req", "-new", *ec, "-keyout", name + ".key", "-out", name + ".csr", "-subj",
                "/CN=" + cn)
        openssl(d, "x509", "-req", "-in", name + ".csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-set_serial", str(serial), "-days", "2", "-out", name + ".pem", "-extfile",
                name + ".ext")
        os.chmod(os.path.join(d, name + ".key"), 0o600)
    return {k: os.path.join(d, k) for k in ("ca.pem", "server.pem", "server.key", "client.pem",
                                            "client.key")}


class AuthTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        if shutil.which("openssl") is None:
            raise AssertionError("the openssl command is missing (scripts/install-deps)")
        cls.tmp = tempfile.TemporaryDirectory()
        cls.pki = make_pki(cls.tmp.name)
        cls.tokens = os.path.join(cls.tmp.name, "tokens")
        with open(cls.tokens, "w", encoding="ascii") as f:
            f.write("# NAME SCOPE MAPS SHA256\n")
            for name, (scope, maps, tok) in TOKENS.items():
                f.write(f"{name} {scope} {maps} {hashlib.sha256(tok.encode()).hexdigest()}\n")
        cls.servers = []

    @classmethod
    def tearDownClass(cls):
        for s in cls.servers:
            s.stop()
            s.cleanup()
        cls.tmp.cleanup()

    def start(self, *flags):
        server = ServerProcess("--auth-tokens", self.tokens, *flags).start()
        self.servers.append(server)
        return server

    def tls_server(self, *flags):
        return self.start("--tls-cert", self.pki["server.pem"], "--tls-key",
                          self.pki["server.key"], *flags)

    def test_tokens_and_tls_decide_every_kind_of_call(self):
        server = self.tls_server()
        ca = self.pki["ca.pem"]
        with semmap.Client(server.address, token=token("root"), tls_ca=ca) as root:
            root.wait_ready()
            root.create_map("field-1", resolution_m=0.2, label_schema="demo")
            root.create_map("town", resolution_m=0.2, label_schema="demo")
        points, labels = street_scene()
        with semmap.Client(server.address, token=token("writer"), tls_ca=ca) as w:
            # Client streaming.
            ack = w.ingest("field-1", points, origin=SENSOR, labels=labels, scan_id="a/1")
            self.assertEqual(w.wait_integrated("field-1", ack.seq).state,
                             semmap.pb.ScanStatus.STATE_INTEGRATED)
            with self.assertRaises(semmap.PermissionDeniedError) as denied:
                w.ingest("town", points, origin=SENSOR, labels=labels, scan_id="a/1")
            self.assertIn("may not call IngestScan on map 'town'", denied.exception.details)
            # Bidi streaming: the token passed, the model does not exist.
            with self.assertRaises(semmap.NotFoundError):
                w.classify_scan("no-such-model", points[:100])
        # The CA as PEM bytes works as well as its path.
        with open(ca, "rb") as f:
            ca_pem = f.read()
        with semmap.Client(server.address, token=token("reader"), tls_ca=ca_pem) as r:
            self.assertEqual(sorted(m.name for m in r.list_maps()), ["field-1", "town"])
            q = r.query_points("field-1", points)  # unary
            self.assertTrue(np.all(q.state == semmap.OCCUPIED))
            region = r.query_region_all("field-1", (2, -4, 0), (8.2, 4, 3))  # server-streaming
            self.assertGreater(len(region), 0)
            with self.assertRaises(semmap.PermissionDeniedError) as denied:
                r.delete_map("field-1")
            self.assertIn("DeleteMap needs admin", denied.exception.details)
            with r.watch("field-1", after_seq=0, timeout_s=20) as feed:
                self.assertEqual(next(iter(feed)).seq, ack.seq)
        for bad in (None, "not-a-token"):
            with semmap.Client(server.address, token=bad, tls_ca=ca) as c:
                with self.assertRaises(semmap.UnauthenticatedError):
                    c.get_map("field-1")
                with self.assertRaises(semmap.UnauthenticatedError):
                    c.get_map("no-such-map")

    def test_plaintext_client_to_a_tls_server_is_unavailable(self):
        server = self.tls_server()
        with semmap.Client(server.address, token=token("root"), timeout_s=10) as c:
            with self.assertRaises(semmap.UnavailableError):
                c.list_maps()

    def test_mutual_tls_needs_a_client_certificate(self):
        server = self.tls_server("--tls-client-ca", self.pki["ca.pem"])
        with semmap.Client(server.address, token=token("root"), tls_ca=self.pki["ca.pem"],
                           timeout_s=10) as c:
            with self.assertRaises(semmap.UnavailableError):
                c.list_maps()
        with semmap.Client(server.address, token=token("root"), tls_ca=self.pki["ca.pem"],
                           tls_cert=self.pki["client.pem"], tls_key=self.pki["client.key"]) as c:
            self.assertEqual(c.list_maps(), [])

    def test_a_token_without_tls_works_on_loopback(self):
        server = self.start()
        with semmap.Client(server.address, token=token("root")) as c:
            c.wait_ready()
            c.create_map("m", resolution_m=0.2, label_schema="demo")
            self.assertEqual([m.name for m in c.list_maps()], ["m"])
        with semmap.Client(server.address) as c:
            with self.assertRaises(semmap.UnauthenticatedError):
                c.list_maps()

    def test_bad_arguments_fail_before_any_call(self):
        with self.assertRaises(ValueError):
            semmap.Client("127.0.0.1:1", tls_ca=self.pki["ca.pem"], tls_cert=self.pki["client.pem"])
        with self.assertRaises(ValueError):
            semmap.Client("127.0.0.1:1", tls_cert=self.pki["client.pem"],
                          tls_key=self.pki["client.key"])
        with self.assertRaises(ValueError) as e:
            semmap.Client("127.0.0.1:1", tls_ca=os.path.join(self.tmp.name, "missing.pem"))
        self.assertIn("tls_ca: cannot read", str(e.exception))


if __name__ == "__main__":
    unittest.main()
