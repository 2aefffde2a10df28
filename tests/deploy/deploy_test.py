#!/usr/bin/env python3
"""The tests of deploy/ (deploy/README.md, "What is tested"), one CTest per command:

    deploy_test.py unit SOURCE_DIR SEMMAPD         systemd-analyze verify and security on the unit
    deploy_test.py manifests SOURCE_DIR            the Kubernetes manifests and the Dockerfile
    deploy_test.py health SOURCE_DIR SEMMAPD SEMMAP  the ConfigMap's TOML runs; `semmap health`
    deploy_test.py runtime-packages SOURCE_DIR SEMMAPD SEMMAP  the container's package list
    deploy_test.py install BUILD_DIR               `cmake --install --prefix /usr` into a DESTDIR

Each prints what it checked and exits 0, or prints what is wrong and exits 1; 77 (CTest's
SKIP_RETURN_CODE) with a reason when a tool it needs is absent. Standard library, plus PyYAML
(python3-yaml) for the manifests when it is installed.
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib

SKIP = 77
FAILURES = []


def check(ok, what):
    if not ok:
        FAILURES.append(what)
        print("FAIL: " + what)
    return ok


def finish(summary):
    if FAILURES:
        print(f"{len(FAILURES)} problem(s)")
        return 1
    print(summary)
    return 0


def read(path):
    with open(path, encoding="utf-8") as f:
        return f.read()


# --- the systemd unit ---------------------------------------------------------------------------

UNIT_MUST_SET = [
    "Type=notify", "WatchdogSec=", "User=semmap", "StateDirectory=semmap",
    "ConfigurationDirectory=semmap", "Restart=on-failure", "ProtectSystem=strict",
    "ProtectHome=", "NoNewPrivileges=yes", "PrivateTmp=yes", "PrivateDevices=yes",
    "RestrictAddressFamilies=AF_INET AF_INET6 AF_UNIX", "SystemCallFilter=@system-service",
    "MemoryDenyWriteExecute=yes", "LimitNOFILE=",
    "ExecStart=/usr/bin/semmapd --config /etc/semmap/semmapd.toml --data-dir ${STATE_DIRECTORY}",
]
MAX_EXPOSURE = 2.0  # systemd-analyze security: 0 (locked down) .. 10 (unprotected)


def test_unit(source, semmapd):
    analyze = shutil.which("systemd-analyze")
    if not analyze:
        print("SKIP: systemd-analyze is not installed (Debian's systemd package)")
        return SKIP
    unit = read(os.path.join(source, "deploy/systemd/semmapd.service"))
    lines = unit.splitlines()
    for directive in UNIT_MUST_SET:
        check(any(l.startswith(directive) for l in lines), f"the unit sets no {directive}")
    sysusers = read(os.path.join(source, "deploy/systemd/semmapd.sysusers.conf"))
    check(re.search(r"^u\s+semmap\s", sysusers, re.M) is not None,
          "semmapd.sysusers.conf creates no user semmap")
    with tempfile.TemporaryDirectory(prefix="semmapd-unit-") as tmp:
        # verify needs ExecStart's binary to exist: the build's semmapd stands in for /usr/bin's.
        path = os.path.join(tmp, "semmapd.service")
        with open(path, "w", encoding="utf-8") as f:
            f.write(unit.replace("/usr/bin/semmapd", os.path.abspath(semmapd)))
        r = subprocess.run([analyze, "verify", "--man=no", path], capture_output=True, text=True,
                           timeout=60)
        out = (r.stdout + r.stderr).strip()
        # verify warns (and still exits 0) for an unknown key or a bad value: any line is a fault.
        check(r.returncode == 0 and out == "",
              f"systemd-analyze verify (exit {r.returncode}) printed:\n{out}")
        r = subprocess.run([analyze, "security", "--offline=yes", "--no-pager", path],
                           capture_output=True, text=True, timeout=60)
        m = re.search(r"Overall exposure level for semmapd\.service: ([0-9.]+)", r.stdout)
        if check(m is not None, f"systemd-analyze security gave no exposure level:\n{r.stdout}"):
            exposure = float(m.group(1))
            check(exposure <= MAX_EXPOSURE,
                  f"the unit's exposure is {exposure}, above {MAX_EXPOSURE}:\n{r.stdout}")
            print(f"exposure level {exposure} (at most {MAX_EXPOSURE})")
    return finish("the unit passes systemd-analyze verify and sets every required directive")


# --- the Kubernetes manifests and the Dockerfile ------------------------------------------------


def toml_keys(text):
    return set(tomllib.loads(text).keys())


def deploy_config_keys(source):
    """Every key of deploy/semmapd.toml, the commented-out ones (unset by default) included."""
    keys = set()
    for line in read(os.path.join(source, "deploy/semmapd.toml")).splitlines():
        m = re.match(r"^(?:# )?([a-z0-9-]+) = ", line)
        if m:
            keys.add(m.group(1))
    return keys


def configmap_toml(docs):
    for d in docs:
        if d.get("kind") == "ConfigMap":
            return d["data"]["semmapd.toml"]
    return None


def load_manifests(source):
    import yaml  # python3-yaml
    docs = []
    folder = os.path.join(source, "deploy/kubernetes")
    for name in sorted(os.listdir(folder)):
        if name.endswith(".yaml") and name != "kustomization.yaml":
            with open(os.path.join(folder, name), encoding="utf-8") as f:
                docs += [d for d in yaml.safe_load_all(f) if d]
    return docs


def test_manifests(source):
    try:
        docs = load_manifests(source)
    except ImportError:
        print("SKIP: python3-yaml is not installed")
        return SKIP
    by_kind = {d["kind"]: d for d in docs}
    check(set(by_kind) >= {"StatefulSet", "Service", "ConfigMap"},
          f"deploy/kubernetes has {sorted(by_kind)}, not a StatefulSet, a Service and a ConfigMap")
    cm_text = configmap_toml(docs) or ""
    cm = tomllib.loads(cm_text)
    known = deploy_config_keys(source)
    stale = sorted(set(cm) - known)
    check(not stale, f"the ConfigMap's semmapd.toml has keys semmapd does not know: {stale}")
    port = int(cm.get("listen", "127.0.0.1:50051").rsplit(":", 1)[1])
    ss = by_kind.get("StatefulSet", {})
    pod = ss.get("spec", {}).get("template", {}).get("spec", {})
    containers = pod.get("containers", [])
    if check(len(containers) == 1, "the StatefulSet has not exactly one container"):
        c = containers[0]
        ports = {p.get("name"): p["containerPort"] for p in c.get("ports", [])}
        check(ports.get("grpc") == port, f"containerPort grpc {ports.get('grpc')} is not the "
              f"ConfigMap's listen port {port}")
        for probe in ("livenessProbe", "readinessProbe"):
            grpc = c.get(probe, {}).get("grpc", {})
            check(grpc.get("port") == port, f"{probe} is no grpc probe on port {port}: {grpc}")
        args = c.get("args", [])
        claims = [t["metadata"]["name"] for t in ss["spec"].get("volumeClaimTemplates", [])]
        check(len(claims) == 1, f"the StatefulSet has volumeClaimTemplates {claims}, not one")
        mounts = {m["name"]: m["mountPath"] for m in c.get("volumeMounts", [])}
        data_dir = args[args.index("--data-dir") + 1] if "--data-dir" in args else None
        check(claims and mounts.get(claims[0]) == data_dir,
              f"--data-dir {data_dir} is not where the claim {claims} is mounted ({mounts})")
        config = args[args.index("--config") + 1] if "--config" in args else None
        check(config in mounts.values(), f"--config {config} is not a mounted file ({mounts})")
    svc = by_kind.get("Service", {}).get("spec", {})
    targets = [p.get("targetPort") for p in svc.get("ports", [])]
    check(targets in (["grpc"], [port]), f"the Service's targetPort {targets} is not the gRPC port")
    check(ss.get("spec", {}).get("serviceName") == by_kind.get("Service", {}).get(
        "metadata", {}).get("name"), "the StatefulSet's serviceName is not the Service")

    dockerfile = read(os.path.join(source, "deploy/container/Dockerfile"))
    froms = re.findall(r"^FROM (\S+)", dockerfile, re.M)
    check(froms == ["debian:bookworm-slim"] * 2, f"the Dockerfile's stages are FROM {froms}")
    for script in ("scripts/install-deps", "scripts/build", "cmake --install",
                   "deploy/container/runtime-packages"):
        check(script in dockerfile, f"the Dockerfile does not run {script}")
    check(re.search(rf"^EXPOSE {port}$", dockerfile, re.M) is not None,
          f"the Dockerfile does not EXPOSE {port}")
    check(re.search(r"^USER (?!root)\S+", dockerfile, re.M) is not None,
          "the Dockerfile runs as root")
    check(re.search(r"^VOLUME /var/lib/semmap$", dockerfile, re.M) is not None,
          "the Dockerfile has no VOLUME for the store")
    check(re.search(rf'HEALTHCHECK[^\n]*\\\n\s*CMD \["/usr/bin/semmap", "health", "--server", '
                    rf'"127.0.0.1:{port}"', dockerfile) is not None,
          "the HEALTHCHECK is not `semmap health` on the gRPC port")

    kubectl = shutil.which("kubectl")
    if kubectl:
        # Offline: kustomize builds the objects from the files without a cluster.
        r = subprocess.run([kubectl, "kustomize", os.path.join(source, "deploy/kubernetes")],
                           capture_output=True, text=True, timeout=60)
        check(r.returncode == 0, f"kubectl kustomize failed:\n{r.stderr}")
        kinds = re.findall(r"^kind: (\w+)$", r.stdout, re.M)
        check(sorted(kinds) == ["ConfigMap", "Service", "StatefulSet"],
              f"kubectl kustomize built {kinds}")
    else:
        print("kubectl is not installed: kustomize build not checked")
    return finish(f"the manifests and the Dockerfile agree on port {port}, the store's volume, "
                  "the probes and the config keys")


# --- the ConfigMap's config under the real semmapd, and `semmap health` -------------------------


def start_semmapd(semmapd, args, log_path):
    log = open(log_path, "wb")
    proc = subprocess.Popen([semmapd, *args], stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        m = re.search(r"listening on port (\d+)", read(log_path))
        if m:
            return proc, int(m.group(1))
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    raise RuntimeError("semmapd did not serve:\n" + read(log_path))


def test_health(source, semmapd, semmap):
    try:
        cm = configmap_toml(load_manifests(source))
    except ImportError:
        cm = None
    with tempfile.TemporaryDirectory(prefix="semmapd-health-") as tmp:
        config = os.path.join(source, "deploy/semmapd.toml")
        if cm is not None:
            # The cluster's config file, its paths and address replaced on the command line
            # (flags win over the file): every key and value of it is read by semmapd.
            config = os.path.join(tmp, "configmap.toml")
            with open(config, "w", encoding="utf-8") as f:
                f.write(cm)
        args = ["--config", config, "--listen", "127.0.0.1:0", "--auth-tokens", "",
                "--data-dir", os.path.join(tmp, "data")]
        proc, port = start_semmapd(semmapd, args, os.path.join(tmp, "log.txt"))
        try:
            r = subprocess.run([semmap, "health", "--server", f"127.0.0.1:{port}"],
                               capture_output=True, text=True, timeout=30)
            check(r.returncode == 0 and r.stdout.strip() == "SERVING",
                  f"semmap health exit {r.returncode}: {r.stdout}{r.stderr}")
        finally:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=60)
        check(rc == 0, f"semmapd exit {rc} after SIGTERM:\n" + read(os.path.join(tmp, "log.txt")))
        # Nobody listens any more: not healthy, and the exit code says so.
        r = subprocess.run([semmap, "health", "--server", f"127.0.0.1:{port}", "--timeout-s", "2"],
                           capture_output=True, text=True, timeout=30)
        check(r.returncode != 0 and "unavailable" in r.stderr + r.stdout,
              f"semmap health of a stopped server: exit {r.returncode}: {r.stdout}{r.stderr}")
    return finish(f"semmapd served with {'the ConfigMap' if cm else 'deploy'}'s semmapd.toml; "
                  "semmap health said SERVING, then failed once it stopped")


# --- the container's runtime packages -----------------------------------------------------------


def test_runtime_packages(source, semmapd, semmap):
    if not shutil.which("dpkg"):
        print("SKIP: no dpkg (not a Debian system)")
        return SKIP
    script = os.path.join(source, "deploy/container/runtime-packages")
    r = subprocess.run([script, semmapd, semmap], capture_output=True, text=True, timeout=300)
    check(r.returncode == 0, f"runtime-packages exit {r.returncode}:\n{r.stderr}")
    pkgs = r.stdout.split()
    for lib in ("libgrpc++", "libprotobuf", "libsystemd0", "libc6"):
        check(any(p.startswith(lib) for p in pkgs), f"no package for {lib} in {pkgs}")
    check(not [p for p in pkgs if p.endswith("-dev")], f"-dev packages in {pkgs}")
    return finish(f"{len(pkgs)} runtime packages, every library of semmapd and semmap mapped")


# --- cmake --install ----------------------------------------------------------------------------

INSTALLED = [
    "usr/bin/semmapd", "usr/bin/semmap",
    "usr/lib/python3/dist-packages/semmap/__init__.py",
    "usr/lib/python3/dist-packages/semmap/client.py",
    "usr/lib/python3/dist-packages/semmap/v1/map_service_pb2.py",
    "usr/lib/systemd/system/semmapd.service",
    "usr/lib/sysusers.d/semmap.conf",
    "etc/semmap/semmapd.toml",
    "usr/share/doc/semmap/README.md", "usr/share/doc/semmap/deploy.md",
    "usr/share/doc/semmap/server.md",
]


def install(build, root, prefix="/usr"):
    env = dict(os.environ, DESTDIR=root)
    r = subprocess.run(["cmake", "--install", build, "--prefix", prefix], env=env,
                       capture_output=True, text=True, timeout=300)
    check(r.returncode == 0, f"cmake --install exit {r.returncode}:\n{r.stdout}{r.stderr}")
    return r.stdout


def test_install(build):
    source = None
    for line in read(os.path.join(build, "CMakeCache.txt")).splitlines():
        if line.startswith("semmap_SOURCE_DIR:STATIC="):
            source = line.split("=", 1)[1]
    with tempfile.TemporaryDirectory(prefix="semmap-install-") as root:
        install(build, root)
        for f in INSTALLED:
            check(os.path.isfile(os.path.join(root, f)), f"{f} is not installed")
        check(os.access(os.path.join(root, "usr/bin/semmapd"), os.X_OK), "semmapd not executable")
        r = subprocess.run([os.path.join(root, "usr/bin/semmapd"), "--help"], capture_output=True,
                           text=True, timeout=30)
        check(r.returncode == 0 and "--data-dir" in r.stdout,
              f"the installed semmapd --help: exit {r.returncode}\n{r.stdout}{r.stderr}")
        unit = read(os.path.join(root, "usr/lib/systemd/system/semmapd.service"))
        check("ExecStart=/usr/bin/semmapd --config /etc/semmap/semmapd.toml" in unit,
              "the installed unit does not start /usr/bin/semmapd with /etc/semmap/semmapd.toml")
        if source:
            check(read(os.path.join(root, "etc/semmap/semmapd.toml")) ==
                  read(os.path.join(source, "deploy/semmapd.toml")),
                  "the installed config is not deploy/semmapd.toml")
        # Debian's python3 imports the installed package from there.
        site = os.path.join(root, "usr/lib/python3/dist-packages")
        r = subprocess.run(["/usr/bin/python3", "-c", "import semmap, semmap.v1.map_service_pb2"],
                           env=dict(os.environ, PYTHONPATH=site), capture_output=True, text=True,
                           timeout=60)
        check(r.returncode == 0, f"import semmap from {site}: {r.stderr}")
        # A config file: an edited one survives the next install, the new example goes beside it.
        config = os.path.join(root, "etc/semmap/semmapd.toml")
        with open(config, "a", encoding="utf-8") as f:
            f.write("workers = 8\n")
        install(build, root)
        check(read(config).endswith("workers = 8\n"), "a second install overwrote the edited config")
        check(os.path.isfile(config + ".new"), "a second install did not put semmapd.toml.new")
        # Another prefix: the unit names that prefix's binary and config folder.
        with tempfile.TemporaryDirectory(prefix="semmap-install-local-") as local:
            install(build, local, "/usr/local")
            unit = read(os.path.join(local, "usr/local/lib/systemd/system/semmapd.service"))
            check("ExecStart=/usr/local/bin/semmapd --config /usr/local/etc/semmap/semmapd.toml"
                  in unit, "the unit under /usr/local does not name /usr/local's paths")
            check(os.path.isfile(os.path.join(local, "usr/local/etc/semmap/semmapd.toml")),
                  "no config under /usr/local/etc/semmap")
    return finish(f"cmake --install --prefix /usr laid out {len(INSTALLED)} files as Debian does; "
                  "the installed semmapd runs")


def main(argv):
    commands = {
        "unit": (test_unit, 2), "manifests": (test_manifests, 1), "health": (test_health, 3),
        "runtime-packages": (test_runtime_packages, 3), "install": (test_install, 1),
    }
    if len(argv) < 2 or argv[1] not in commands or len(argv) - 2 != commands[argv[1]][1]:
        print(__doc__)
        return 2
    fn, _ = commands[argv[1]]
    return fn(*argv[2:])


if __name__ == "__main__":
    sys.exit(main(sys.argv))
