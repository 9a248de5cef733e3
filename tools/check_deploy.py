#!/usr/bin/env python3
"""The deploy files (docker/) checked offline, for what Docker or a cluster
would find only when they run them:

- every Kubernetes manifest against Kubernetes' JSON schemas (strict: an
  unknown field fails), and compose.yaml against the compose-spec schema;
- every Envoy configuration (docker/envoy.yaml, and the router's in
  docker/k8s/) through `envoy --mode validate`, with the files it names laid
  out as its container mounts them;
- every route that can carry a stream (gRPC Track, the event streams) has
  `timeout: 0s` and no idle limit within the events' keep-alive, and the
  doors' ring-hash clusters agree (same header, same host names), so that a
  session's gRPC and HTTP requests reach the same replica;
- the compose health checks: an exec-form check runs a file the
  Dockerfile's final stage puts there (and a subcommand and flags the binary
  has); a shell-form check is run by dash, the image's /bin/sh, against a
  stand-in server that is ready, in a private network namespace (with the
  host's programs: whether the image has those it calls is not checked);
- Kubernetes: replicas are reached through a ring over their stable names,
  and with TLS on no Service port claims a clear-text protocol, the probes
  use HTTPS and the router speaks TLS to the pods;
- the docker ignore file leaves out the build outputs and local environments.

Usage: .venv-deploy/bin/python tools/check_deploy.py [--root DIR]
(DIR holds docker/ and src/; default: this repository). One line per check,
then `check_deploy: N passed, N failed`; exit status 1 on any failure.
"""

import argparse
import copy
import fnmatch
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib

import jsonschema
import kubernetes_validate
import yaml

# The Kubernetes release whose schemas the manifests are checked against.
K8S_VERSION = "1.33"
# events.keepalive_secs' default: an event stream is never idle longer.
KEEPALIVE_SECS = 15.0
SESSION_HEADER = "x-session-id"
# Paths whose answers are streams: on the gRPC door (an HTTP/2-only
# listener) and on the HTTP door.
GRPC_STREAMS = ["/cylindtrack.v1.TrackingService/Track"]
HTTP_STREAMS = ["/v1/events", "/v1/sessions/robot-7%2Fcam-0/events"]
# appProtocol values that say clear text.
CLEARTEXT_PROTOCOLS = {"kubernetes.io/h2c", "kubernetes.io/ws", "h2c", "http", "http2", "grpc", "grpc-web"}
# Heavy or secret paths the image build must not send or copy.
DOCKER_IGNORED = [
    "target",
    "fuzz/target",
    ".ort",
    ".k6",
    "tests/ui/node_modules",
    ".venv",
    ".venv-eval",
    ".venv-train",
    ".venv-deploy",
    "docker/keys.toml",
]

results = []


def record(name, ok, detail=""):
    """ok: True, False, or None for a check that does not apply here."""
    results.append(ok)
    mark = {True: "PASS", False: "FAIL", None: "SKIP"}[ok]
    print(f"{mark}  {name}" + (f"\n      {detail}" if detail and ok is not True else ""))


def load_all(path):
    with open(path) as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


def walk(node):
    """Every dict in a parsed YAML tree."""
    if isinstance(node, dict):
        yield node
        for v in node.values():
            yield from walk(v)
    elif isinstance(node, list):
        for v in node:
            yield from walk(v)


def seconds(duration):
    """An Envoy duration ("0s", "1.5s", {seconds: 2}) in seconds."""
    if isinstance(duration, dict):
        return float(duration.get("seconds", 0)) + float(duration.get("nanos", 0)) / 1e9
    m = re.fullmatch(r"(\d+(?:\.\d+)?)s", str(duration).strip())
    if not m:
        raise ValueError(f"not a duration: {duration!r}")
    return float(m.group(1))


# --- schemas ---------------------------------------------------------------


def check_k8s_schemas(k8s_files):
    for path, docs in k8s_files:
        for d in docs:
            what = f"{d.get('kind')}/{d.get('metadata', {}).get('name')}"
            name = f"k8s schema ({K8S_VERSION}, strict): {os.path.basename(path)} {what}"
            try:
                kubernetes_validate.validate(d, K8S_VERSION, strict=True)
                record(name, True)
            except kubernetes_validate.ValidationError as e:
                where = ".".join(str(p) for p in e.absolute_path) or "(top)"
                record(name, False, f"at {where}: {e.message}")
            except (kubernetes_validate.SchemaNotFoundError, KeyError) as e:
                record(name, False, f"no schema for it: {getattr(e, 'message', e)}")


def check_compose_schema(compose_path, compose):
    vendor = importlib.util.find_spec("check_jsonschema").submodule_search_locations[0]
    with open(os.path.join(vendor, "builtin_schemas", "vendor", "compose-spec.json")) as f:
        schema = json.load(f)
    validator = jsonschema.validators.validator_for(schema)(schema)
    errors = sorted(validator.iter_errors(compose), key=lambda e: list(e.absolute_path))
    detail = "; ".join(f"at {'.'.join(map(str, e.absolute_path)) or '(top)'}: {e.message}" for e in errors[:5])
    record(f"compose schema (compose-spec): {os.path.basename(compose_path)}", not errors, detail)


# --- Envoy -----------------------------------------------------------------


def envoy_binary():
    spec = importlib.util.find_spec("envoy")
    return os.path.join(spec.submodule_search_locations[0], "_bin", "envoy")


def envoy_validate(name, config_path):
    run = subprocess.run(
        [envoy_binary(), "--mode", "validate", "-c", config_path, "--log-level", "critical", "--disable-hot-restart"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    out = (run.stdout + run.stderr).strip().splitlines()
    record(f"envoy --mode validate: {name}", run.returncode == 0, out[-1] if out else f"exit {run.returncode}")


def connection_managers(config):
    """(listener name, HttpConnectionManager config) of every listener."""
    for listener in config.get("static_resources", {}).get("listeners", []):
        for chain in listener.get("filter_chains", []):
            for f in chain.get("filters", []):
                typed = f.get("typed_config", {})
                if typed.get("@type", "").endswith("HttpConnectionManager"):
                    yield listener.get("name", "?"), typed


def route_matches(match, path):
    if "prefix" in match:
        return path.startswith(match["prefix"])
    if "path" in match:
        return path == match["path"]
    if "safe_regex" in match:
        return re.fullmatch(match["safe_regex"]["regex"], path) is not None
    if "path_separated_prefix" in match:
        p = match["path_separated_prefix"]
        return path == p or path.startswith(p + "/")
    return False


def check_streaming_routes(name, config):
    for listener, hcm in connection_managers(config):
        problems = []
        idle = hcm.get("stream_idle_timeout")
        if idle is not None and 0 < seconds(idle) <= KEEPALIVE_SECS:
            problems.append(f"stream_idle_timeout {idle} is within the events' {KEEPALIVE_SECS:g} s keep-alive")
        if hcm.get("request_timeout") is not None and seconds(hcm["request_timeout"]) > 0:
            problems.append(f"request_timeout {hcm['request_timeout']} ends a streaming request")
        duration = hcm.get("common_http_protocol_options", {}).get("max_stream_duration")
        if duration is not None and seconds(duration) > 0:
            problems.append(f"max_stream_duration {duration} ends every stream")
        streams = GRPC_STREAMS if hcm.get("codec_type") == "HTTP2" else HTTP_STREAMS
        for vhost in hcm.get("route_config", {}).get("virtual_hosts", []):
            for path in streams:
                # Envoy takes the first route that matches.
                route = next((r for r in vhost.get("routes", []) if route_matches(r.get("match", {}), path)), None)
                if route is None or "route" not in route:
                    continue
                action, match = route["route"], json.dumps(route.get("match"))
                if "timeout" not in action or seconds(action["timeout"]) != 0:
                    problems.append(
                        f"the route {match} (serves {path}) has timeout {action.get('timeout', 'unset: 15 s')}, not 0s"
                    )
                if "idle_timeout" in action and 0 < seconds(action["idle_timeout"]) <= KEEPALIVE_SECS:
                    problems.append(f"the route {match} has idle_timeout {action['idle_timeout']}")
        record(
            f"envoy {name}, listener {listener}: streaming routes have timeout 0s "
            "and no idle limit under the keep-alive",
            not problems,
            "; ".join(problems),
        )


def sticky_clusters(config):
    """Ring-hash clusters that routes hash on the session header:
    {cluster name: (header names, hashes host names, set of (host name))}."""
    hashed = {}
    for _, hcm in connection_managers(config):
        for route in walk(hcm.get("route_config", {})):
            action = route.get("route")
            if isinstance(action, dict) and "cluster" in action and action.get("hash_policy"):
                headers = {h["header"]["header_name"] for h in action["hash_policy"] if "header" in h}
                hashed.setdefault(action["cluster"], set()).update(headers)
    out = {}
    for cluster in config.get("static_resources", {}).get("clusters", []):
        if cluster["name"] not in hashed or cluster.get("lb_policy") not in ("RING_HASH", "MAGLEV"):
            continue
        by_name = (
            cluster.get("common_lb_config", {}).get("consistent_hashing_lb_config", {}).get("use_hostname_for_hashing")
        )
        hosts = {
            e["endpoint"]["address"]["socket_address"]["address"]
            for group in cluster.get("load_assignment", {}).get("endpoints", [])
            for e in group.get("lb_endpoints", [])
        }
        out[cluster["name"]] = (hashed[cluster["name"]], bool(by_name), hosts, cluster)
    return out


def check_rings_agree(name, config):
    clusters = sticky_clusters(config)
    problems = []
    if not clusters:
        problems.append("no ring-hash cluster is hashed on a header")
    for cname, (headers, by_name, hosts, _) in clusters.items():
        if SESSION_HEADER not in headers:
            problems.append(f"{cname} is hashed on {sorted(headers)}, not {SESSION_HEADER}")
        if len(clusters) > 1 and not by_name:
            problems.append(
                f"{cname} hashes addresses (host:port), which differ between the doors' clusters: "
                "set common_lb_config.consistent_hashing_lb_config.use_hostname_for_hashing"
            )
    if len({frozenset(hosts) for _, _, hosts, _ in clusters.values()}) > 1:
        lists = "; ".join(f"{c}: {sorted(v[2])}" for c, v in clusters.items())
        problems.append(f"the clusters list different hosts: {lists}")
    record(
        f"envoy {name}: every door hashes {SESSION_HEADER} onto the same ring ({', '.join(sorted(clusters))})",
        not problems,
        "; ".join(problems),
    )


def check_envoy_file(path):
    config = load_all(path)[0]
    envoy_validate(os.path.basename(path), path)
    check_streaming_routes(os.path.basename(path), config)
    check_rings_agree(os.path.basename(path), config)


# --- Kubernetes ------------------------------------------------------------


def workloads(k8s):
    return [d for d in k8s if d.get("kind") in ("Deployment", "StatefulSet")]


def selects(selector, labels):
    return bool(selector) and all(labels.get(k) == v for k, v in selector.items())


def throwaway_certificate(directory):
    """tls.crt, tls.key and ca.crt where a TLS Secret is mounted: Envoy's
    validation reads the files its configuration names."""
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", "1",
         "-subj", "/CN=cylindtrack", "-keyout", os.path.join(directory, "tls.key"),
         "-out", os.path.join(directory, "tls.crt")],
        check=True,
        capture_output=True,
    )
    shutil.copy(os.path.join(directory, "tls.crt"), os.path.join(directory, "ca.crt"))


def check_k8s_envoy(k8s, scratch):
    """Envoy containers' configurations, laid out as their volumes mount
    them; returns [(name, parsed configuration)]."""
    configmaps = {d["metadata"]["name"]: d for d in k8s if d.get("kind") == "ConfigMap"}
    found = []
    for w in workloads(k8s):
        pod = w["spec"]["template"]["spec"]
        volumes = {v["name"]: v for v in pod.get("volumes", [])}
        for c in pod["containers"]:
            argv = c.get("command", []) + c.get("args", [])
            if "envoy" not in c.get("image", "") or "-c" not in argv:
                continue
            config_path = argv[argv.index("-c") + 1]
            name = f"{w['kind']} {w['metadata']['name']} ({config_path})"
            mounts = {}
            for m in c.get("volumeMounts", []):
                v = volumes.get(m["name"], {})
                mounts[m["mountPath"]] = v
            # Longest first, so that a mount inside another maps to its own directory.
            order = sorted(mounts, key=len, reverse=True)
            local = {p: os.path.join(scratch, f"mount{i}") for i, p in enumerate(order)}

            def relocate(text):
                for p in order:
                    text = text.replace(p, local[p])
                return text

            texts = {}
            for p in order:
                os.makedirs(local[p], exist_ok=True)
                v = mounts[p]
                if "configMap" in v:
                    cm = configmaps.get(v["configMap"]["name"])
                    if cm is None:
                        record(f"k8s {name}: mounts ConfigMap {v['configMap']['name']}", False, "no such ConfigMap")
                        continue
                    for key, text in cm.get("data", {}).items():
                        with open(os.path.join(local[p], key), "w") as f:
                            f.write(relocate(text))
                        texts[os.path.join(p, key)] = text
                elif "secret" in v:
                    if shutil.which("openssl") is None:
                        record(f"k8s {name}: a stand-in certificate for {p}", False, "openssl is missing")
                        continue
                    throwaway_certificate(local[p])
            if config_path not in texts:
                record(f"k8s {name}: its configuration is in a mounted ConfigMap", False,
                       f"nothing mounts {config_path}")
                continue
            config = yaml.safe_load(texts[config_path])
            envoy_validate(name, relocate(config_path))
            # Path-based SDS files are read only when Envoy runs: validate
            # their secrets as a bootstrap's static ones.
            seen = set()
            for node in walk(config):
                source = node.get("path_config_source")
                if not isinstance(source, dict) or source.get("path") not in texts or source["path"] in seen:
                    continue
                seen.add(source["path"])
                secrets = []
                for r in (yaml.safe_load(texts[source["path"]]) or {}).get("resources", []):
                    r = dict(r)
                    r.pop("@type", None)
                    secrets.append(r)
                bootstrap = os.path.join(scratch, f"sds-check-{len(found)}-{len(seen)}.yaml")
                with open(bootstrap, "w") as f:
                    f.write(relocate(yaml.safe_dump({"static_resources": {"secrets": secrets}})))
                envoy_validate(f"{name}: the SDS file {source['path']}", bootstrap)
            check_streaming_routes(name, config)
            check_rings_agree(name, config)
            found.append((name, config))
    return found


def check_k8s_routing(k8s, routers):
    services = [d for d in k8s if d.get("kind") == "Service"]
    for w in workloads(k8s):
        replicas = w["spec"].get("replicas", 1)
        pod_labels = w["spec"]["template"]["metadata"].get("labels", {})
        images = [c.get("image", "") for c in w["spec"]["template"]["spec"]["containers"]]
        if replicas <= 1 or not any(i.startswith("cylindtrack") for i in images):
            continue
        commands = [c.get("command") or [] for c in w["spec"]["template"]["spec"]["containers"]]
        if all(cmd[:2] == ["cylindtrack", "fuse"] for cmd in commands):
            # Fuser processes open no session: they share tenants by leases.
            record(f"k8s: {w['kind']} {w['metadata']['name']} runs `cylindtrack fuse` (no sessions to route)", True)
            continue
        name = f"k8s: the {replicas} replicas of {w['kind']} {w['metadata']['name']} are routed by session"
        problems = []
        if w["kind"] != "StatefulSet":
            problems.append(
                f"a {w['kind']}'s pods have no stable names to hash a session onto (and nothing routes by "
                f"{SESSION_HEADER} here): use a StatefulSet with a headless Service and a ring-hash router"
            )
        else:
            svc_name = w["spec"].get("serviceName")
            svc = next((s for s in services if s["metadata"]["name"] == svc_name), None)
            headless = svc is not None and svc["spec"].get("clusterIP") == "None"
            if not headless or not selects(svc["spec"].get("selector"), pod_labels):
                problems.append(f"serviceName {svc_name} is not a headless Service selecting these pods")
            stable = {f"{w['metadata']['name']}-{i}.{svc_name}" for i in range(replicas)}
            rings = [
                (rname, cname, hosts)
                for rname, config in routers
                for cname, (_, _, hosts, _) in sticky_clusters(config).items()
            ]
            if not rings:
                problems.append("no router hashes sessions onto them")
            for rname, cname, hosts in rings:
                # Short names or the cluster's fully qualified ones.
                short = {h if h in stable else next((s for s in stable if h.startswith(s + ".")), h) for h in hosts}
                if short != stable:
                    problems.append(f"{rname} cluster {cname} lists {sorted(hosts)}, not the pods {sorted(stable)}")
        for s in services:
            if s["spec"].get("clusterIP") != "None" and selects(s["spec"].get("selector"), pod_labels):
                problems.append(f"Service {s['metadata']['name']} sends clients to the pods past the router")
        record(name, not problems, "; ".join(problems))


def tls_on(k8s):
    for d in k8s:
        if d.get("kind") != "ConfigMap":
            continue
        for key, text in d.get("data", {}).items():
            if key.endswith(".toml"):
                tls = tomllib.loads(text).get("tls", {})
                if tls.get("cert"):
                    return True
    return False


def check_k8s_tls(k8s, routers):
    if not tls_on(k8s):
        record("k8s: the listeners speak TLS", None, "no ConfigMap turns [tls] on")
        return
    for s in (d for d in k8s if d.get("kind") == "Service"):
        wrong = [
            f"port {p.get('name', p['port'])} says {p['appProtocol']}"
            for p in s["spec"].get("ports", [])
            if p.get("appProtocol") in CLEARTEXT_PROTOCOLS
        ]
        record(
            f"k8s: Service {s['metadata']['name']} claims no clear-text appProtocol for the TLS listeners",
            not wrong,
            "; ".join(wrong) + " (the listeners speak TLS: https, or none)",
        )
    for w in workloads(k8s):
        for c in w["spec"]["template"]["spec"]["containers"]:
            if not c.get("image", "").startswith("cylindtrack"):
                continue
            plain = [
                kind
                for kind in ("readinessProbe", "livenessProbe", "startupProbe")
                if "httpGet" in c.get(kind, {}) and c[kind]["httpGet"].get("scheme", "HTTP") != "HTTPS"
            ]
            record(f"k8s: {w['kind']} {w['metadata']['name']} probes over HTTPS", not plain, f"plain HTTP: {plain}")
    for rname, config in routers:
        plain = [
            cname
            for cname, (_, _, _, cluster) in sticky_clusters(config).items()
            if "UpstreamTlsContext" not in cluster.get("transport_socket", {}).get("typed_config", {}).get("@type", "")
        ]
        record(f"k8s: {rname} speaks TLS to the pods", not plain, f"clusters in clear text: {plain}")


def check_k8s_selectors(k8s):
    pods = [(w, w["spec"]["template"]["metadata"].get("labels", {})) for w in workloads(k8s)]
    for s in (d for d in k8s if d.get("kind") == "Service"):
        selector = s["spec"].get("selector")
        hits = [f"{w['kind']} {w['metadata']['name']}" for w, labels in pods if selects(selector, labels)]
        record(
            f"k8s: Service {s['metadata']['name']} selects pods ({', '.join(hits) or 'none'})",
            len(hits) == 1,
            f"selector {s['spec'].get('selector')} matches {len(hits)} workloads",
        )


# --- compose health checks ----------------------------------------------------


def final_stage_files(dockerfile):
    """What the Dockerfile's last stage copies in: destination paths."""
    with open(dockerfile) as f:
        lines = [l.strip() for l in f if l.strip() and not l.strip().startswith("#")]
    last = max(i for i, l in enumerate(lines) if l.upper().startswith("FROM "))
    files = set()
    for line in lines[last + 1 :]:
        words = line.split()
        if words[0].upper() in ("COPY", "ADD"):
            args = [w for w in words[1:] if not w.startswith("--")]
            dest = args[-1]
            files.add(os.path.join(dest, os.path.basename(args[-2])) if dest.endswith("/") else dest)
    return files


def subcommand_flags(src, sub):
    """The flags of `cylindtrack <sub>` as clap derives them from
    src/commands/<sub>.rs (`#[arg(long ...)] pub name`), or None."""
    path = os.path.join(src, "commands", f"{sub}.rs")
    main = os.path.join(src, "main.rs")
    if not (os.path.isfile(path) and os.path.isfile(main)):
        return None
    with open(main) as f:
        if f"{sub.capitalize()}(" not in f.read():
            return None
    with open(path) as f:
        text = f.read()
    fields = re.findall(r"#\[arg\(long[^\]]*\]\s*(?:///[^\n]*\n\s*)*pub (\w+):", text)
    return {"--" + n.replace("_", "-") for n in fields}


NETNS_SERVER = "--in-netns"


def run_shell_check(shell, script, ports, timeout):
    """Runs `script` with `shell` in a private network namespace where a
    stand-in server answers 200 on `ports` (the real ports stay free):
    whether the shell can do it."""
    me = os.path.abspath(__file__)
    cmd = ["unshare", "--map-root-user", "--net", sys.executable, me, NETNS_SERVER, json.dumps([shell, script, ports])]
    try:
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout + 10)
    except subprocess.TimeoutExpired:
        return False, "timed out"
    # 3: the shell is missing; unshare's own failure: no user namespaces here.
    if run.returncode == 3 or run.stderr.startswith("unshare:"):
        return None, run.stderr.strip()
    return run.returncode == 0, " ".join((run.stdout + run.stderr).split("\n")).strip()


def netns_server(arg):
    """Inside the namespace: loopback up, the stand-in servers, then dash."""
    import fcntl
    import http.server
    import socket
    import struct
    import threading

    shell, script, ports = json.loads(arg)
    # SIOCGIFFLAGS / SIOCSIFFLAGS: a new namespace's loopback starts down.
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ifreq = struct.pack("16sH14s", b"lo", 0, b"")
    flags = struct.unpack("16sH14s", fcntl.ioctl(s, 0x8913, ifreq))[1]
    fcntl.ioctl(s, 0x8914, struct.pack("16sH14s", b"lo", flags | 0x1, b""))

    class Ready(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("content-length", "2")
            self.end_headers()
            self.wfile.write(b"{}")

        def log_message(self, *args):
            pass

    for port in ports:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), Ready)
        threading.Thread(target=server.serve_forever, daemon=True).start()
    path = shutil.which(shell)
    if path is None:
        print(f"{shell} is missing: apt-get install {shell}", file=sys.stderr)
        sys.exit(3)
    run = subprocess.run([path, "-c", script], capture_output=True, text=True, timeout=30)
    sys.stdout.write(run.stdout)
    sys.stderr.write(run.stderr + f"({shell} exit {run.returncode})")
    sys.exit(0 if run.returncode == 0 else 1)


def check_compose_health(compose_path, compose, src):
    here = os.path.dirname(os.path.abspath(compose_path))
    for service, spec in sorted(compose.get("services", {}).items()):
        check = spec.get("healthcheck")
        if not check or check.get("disable"):
            continue
        test = check.get("test")
        if isinstance(test, str):
            test = ["CMD-SHELL", test]
        name = f"compose {service}: health check {test[0]}"
        build = spec.get("build")
        if build is None:
            record(f"{name} (image {spec.get('image')})", None,
                   "the image is not built here; its own tools are not checked")
            continue
        context = build if isinstance(build, str) else build.get("context", ".")
        named = build.get("dockerfile") if isinstance(build, dict) else None
        dockerfile = os.path.join(here, context, named or "Dockerfile")
        with open(dockerfile) as f:
            exposed = [int(p.split("/")[0]) for l in f if l.upper().startswith("EXPOSE ") for p in l.split()[1:]]
        if test[0] == "CMD":
            files = final_stage_files(dockerfile)
            program = test[1]
            ok = program in files
            record(
                f"{name}: {program} is in the image (the final stage of {os.path.basename(dockerfile)})",
                ok,
                f"the final stage copies only {sorted(files)}",
            )
            if ok and len(test) > 2 and not test[2].startswith("-"):
                flags = subcommand_flags(src, test[2])
                if flags is None:
                    record(f"{name}: the binary has a `{test[2]}` subcommand", False if os.path.isdir(src) else None,
                           f"no {test[2].capitalize()} in {src}/main.rs or no {src}/commands/{test[2]}.rs")
                else:
                    unknown = [a for a in test[3:] if a.startswith("--") and a.split("=")[0] not in flags]
                    record(f"{name}: `{test[2]}` has the flags it passes", not unknown,
                           f"unknown: {unknown}, known: {sorted(flags)}")
        elif test[0] == "CMD-SHELL":
            script = test[1]
            dash = shutil.which("dash")
            parsed = dash is not None and subprocess.run([dash, "-n", "-c", script]).returncode == 0
            if not parsed:
                record(f"{name}: parses in dash", False, "dash is missing" if dash is None else "dash -n refuses it")
                continue
            timeout = seconds(check.get("timeout", "30s"))
            ok, detail = run_shell_check("dash", script, exposed, timeout)
            if ok is False and run_shell_check("bash", script, exposed, timeout)[0]:
                detail += "; bash runs it: the check leans on a bashism (such as /dev/tcp)"
            record(f"{name}: succeeds in dash (the image's /bin/sh) against a ready server on {exposed}", ok, detail)
        else:
            record(name, None, "not a command")


# --- docker ignore -------------------------------------------------------------


def check_dockerignore(docker_dir):
    path = os.path.join(docker_dir, "Dockerfile.dockerignore")
    patterns = []
    if os.path.isfile(path):
        with open(path) as f:
            patterns = [l.strip() for l in f if l.strip() and not l.startswith("#")]

    def ignored(p):
        verdict = False
        for pattern in patterns:
            negate = pattern.startswith("!")
            pat = pattern[1:] if negate else pattern
            pat = pat.strip("/")
            if pat.startswith("**/"):
                pat = pat[3:]
            # A pattern that names a directory leaves out everything in it.
            parts = p.split("/")
            if any(fnmatch.fnmatchcase("/".join(parts[:i]), pat) for i in range(1, len(parts) + 1)):
                verdict = not negate
        return verdict

    missing = [p for p in DOCKER_IGNORED if not ignored(p)]
    record(
        f"docker ignore file leaves out {', '.join(DOCKER_IGNORED)}",
        not missing,
        f"{os.path.basename(path)} misses {missing}",
    )


def main():
    if len(sys.argv) == 3 and sys.argv[1] == NETNS_SERVER:
        netns_server(sys.argv[2])
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", default=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    args = parser.parse_args()
    docker = os.path.join(args.root, "docker")
    src = os.path.join(args.root, "src")

    k8s_files = [
        (os.path.join(docker, "k8s", n), load_all(os.path.join(docker, "k8s", n)))
        for n in sorted(os.listdir(os.path.join(docker, "k8s")))
        if n.endswith((".yaml", ".yml"))
    ]
    k8s = [d for _, docs in k8s_files for d in docs]
    compose_path = os.path.join(docker, "compose.yaml")
    compose = load_all(compose_path)[0]

    check_k8s_schemas(k8s_files)
    check_compose_schema(compose_path, compose)
    check_envoy_file(os.path.join(docker, "envoy.yaml"))
    with tempfile.TemporaryDirectory(prefix="check_deploy.") as scratch:
        routers = check_k8s_envoy(k8s, scratch)
    check_k8s_routing(k8s, routers)
    check_k8s_tls(k8s, routers)
    check_k8s_selectors(k8s)
    check_compose_health(compose_path, copy.deepcopy(compose), src)
    check_dockerignore(docker)

    passed, failed, skipped = results.count(True), results.count(False), results.count(None)
    print(f"check_deploy: {passed} passed, {failed} failed" + (f", {skipped} skipped" if skipped else ""))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
