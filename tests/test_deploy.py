"""deploy/: the compose file and the Kubernetes manifests validate against their schemas
(the compose-spec JSON schema vendored in deploy/schemas/, the Kubernetes schemas shipped by
the ``kubernetes-validate`` package), say what the classroom needs (private mode, token from
the environment / a Secret, readiness on /api/health, sticky routing), and the nginx config
really keeps a browser on one replica: two ``tissue serve`` processes behind a local nginx
(Debian's ``nginx-light``; skipped only when nginx is missing and CI is unset)."""

from __future__ import annotations

import asyncio
import copy
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)


def _compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def _k8s() -> dict[str, dict]:
    out = {}
    for f in sorted((DEPLOY / "k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(f.read_text()):
            out[doc["kind"]] = doc
    return out


def _check_compose(doc: dict, tmp_path: Path) -> subprocess.CompletedProcess:
    f = tmp_path / "compose.yaml"
    f.write_text(yaml.safe_dump(doc))
    return subprocess.run([sys.executable, "-m", "check_jsonschema", "--schemafile",
                           str(DEPLOY / "schemas" / "compose-spec.json"), str(f)],
                          capture_output=True, text=True, timeout=120)


def test_compose_file_validates_and_a_broken_one_does_not(tmp_path):
    r = subprocess.run([sys.executable, "-m", "check_jsonschema", "--schemafile",
                        str(DEPLOY / "schemas" / "compose-spec.json"),
                        str(DEPLOY / "compose.yaml")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    bad = _compose()
    bad["services"]["proxy"]["portz"] = ["80:80"]  # a typo the schema must catch
    assert _check_compose(bad, tmp_path).returncode != 0
    bad = _compose()
    bad["services"]["replica-1"]["restart"] = 3
    assert _check_compose(bad, tmp_path).returncode != 0


def test_compose_runs_private_replicas_behind_the_sticky_proxy():
    doc = _compose()
    replicas = sorted(n for n in doc["services"] if n.startswith("replica-"))
    assert len(replicas) >= 2
    for n in replicas:
        svc = doc["services"][n]
        cmd = " ".join(svc["command"])
        assert "--mode private" in cmd and "--host 0.0.0.0" in cmd
        assert "TISSUE_TOKEN" in svc["environment"]  # from the environment, not the file
        assert svc["image"] == doc["services"][replicas[0]]["image"]  # identical replicas
    proxy = doc["services"]["proxy"]
    assert any("nginx/tissue.conf" in v for v in proxy["volumes"])
    conf = (DEPLOY / "nginx" / "tissue.conf").read_text()
    ups = dict(re.findall(r"upstream (\w+) \{(.*?)\}", conf, re.S))
    assert set(ups) == {"tissue"}  # one port per replica: page, websocket and /api
    body = ups["tissue"]
    assert "hash $tissue_route;" in body and "consistent" not in body
    assert re.findall(r"server ([\w-]+):(\d+);", body) == [(r, "8080") for r in replicas]
    assert "proxy_set_header Host $http_host;" in conf  # the replicas check the public Host
    from tissue_app.web.gateway import Policy, allowed_hosts

    for n in replicas:
        cmd = doc["services"][n]["command"]
        assert "--allow-host" in cmd and "--api-port" not in cmd
        # the names a browser opens the published port by (TISSUE_PUBLIC_HOST unset) pass
        # the replica's Host check; another name does not
        extra = [re.sub(r"\$\{TISSUE_PUBLIC_HOST:-([^}]*)\}", r"\1", cmd[i + 1])
                 for i, a in enumerate(cmd) if a == "--allow-host"]
        port = int(cmd[cmd.index("--port") + 1])
        policy = Policy(hosts=allowed_hosts("0.0.0.0", port, extra), port=port, wildcard=True)
        published = proxy["ports"][0].split(":")[0]
        for host in (f"localhost:{published}", f"127.0.0.1:{published}"):
            assert policy.host_ok(host), (host, extra)
        assert not policy.host_ok(f"evil.example:{published}")


def test_kubernetes_manifests_validate_and_a_broken_one_does_not():
    import kubernetes_validate

    docs = _k8s()
    assert set(docs) == {"Deployment", "Service", "Ingress", "Secret"}
    for doc in docs.values():
        kubernetes_validate.validate(doc, "1.37.0", strict=True)  # raises when invalid
    bad = copy.deepcopy(docs["Deployment"])
    bad["spec"]["template"]["spec"]["containers"][0]["readinessProbe"]["httpGet"]["port"] = [1]
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, "1.37.0", strict=True)
    bad = copy.deepcopy(docs["Service"])
    bad["spec"]["sessionAffinityz"] = "ClientIP"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, "1.37.0", strict=True)


def test_kubernetes_readiness_token_and_affinity():
    docs = _k8s()
    c = docs["Deployment"]["spec"]["template"]["spec"]["containers"][0]
    # ready = serving: a full pod must stay in the Service, or its students lose their
    # tissue on a reload (tests/app/test_sessions.py: a reload on a full server)
    assert c["readinessProbe"]["httpGet"]["path"] == "/api/health"
    assert c["livenessProbe"]["httpGet"]["path"] == "/api/health"
    env = {e["name"]: e for e in c["env"]}
    assert env["TISSUE_TOKEN"]["valueFrom"]["secretKeyRef"]["name"] == \
        docs["Secret"]["metadata"]["name"]
    assert "--mode" in c["args"] and c["args"][c["args"].index("--mode") + 1] == "private"
    # the pods answer to the Ingress' host name (their front refuses other Host names)
    hosts = [r["host"] for r in docs["Ingress"]["spec"]["rules"]]
    assert c["args"][c["args"].index("--allow-host") + 1] in hosts
    assert docs["Service"]["spec"]["sessionAffinity"] == "ClientIP"
    ann = docs["Ingress"]["metadata"]["annotations"]
    assert ann["nginx.ingress.kubernetes.io/affinity"] == "cookie"
    assert int(ann["nginx.ingress.kubernetes.io/proxy-read-timeout"]) >= 3600


# ------------------------------------------------------------------ a real proxy


def _local_conf(conf: str, replicas: list[str], port: int, prefix: Path) -> str:
    """deploy/nginx/tissue.conf with the replicas replaced by local servers and a listen port
    of our own, wrapped in a minimal nginx.conf (everything else as shipped)."""
    conf = re.sub(r"(upstream tissue \{\s*hash \$tissue_route;).*?\}",
                  lambda m: m.group(1) + "".join(f"\n    server {v};" for v in replicas) + "\n}",
                  conf, flags=re.S)
    conf = conf.replace("listen 80;", f"listen 127.0.0.1:{port};")
    return (f"worker_processes 1;\npid {prefix}/nginx.pid;\nerror_log {prefix}/error.log;\n"
            f"events {{ worker_connections 256; }}\nhttp {{\n"
            f"access_log off;\nclient_body_temp_path {prefix}/body;\n"
            f"proxy_temp_path {prefix}/proxy;\n{conf}\n}}\n")


@pytest.fixture(scope="module")
def balanced(tmp_path_factory):
    if NGINX is None:
        if os.environ.get("CI"):
            pytest.fail("nginx is missing (CI installs nginx-light, see .ci/run)")
        pytest.skip("nginx missing (and CI unset)")
    from tissue_tools.load import ServerProcess, free_port

    prefix = tmp_path_factory.mktemp("nginx")
    port = free_port()
    # the replicas answer to the proxy's public name, as deploy/compose.yaml configures them;
    # one process each (--workers 1): the routing under test is nginx's, between replicas (a
    # replica's own worker pool: tests/app/test_workers.py)
    servers = [ServerProcess("heart", extra_args=["--mode", "private", "--max-sessions", "16",
                                                  "--workers", "1", "--trusted-proxy",
                                                  "127.0.0.1", "--sessions-per-client", "16",
                                                  "--allow-host", f"127.0.0.1:{port}"])
               for _ in range(2)]
    for s in servers:
        s.start()
    hostports = [s.viewer_url.split("//")[1].rstrip("/") for s in servers]
    conf = prefix / "nginx.conf"
    conf.write_text(_local_conf((DEPLOY / "nginx" / "tissue.conf").read_text(), hostports,
                                port, prefix))
    proc = subprocess.Popen([NGINX, "-c", str(conf), "-p", str(prefix), "-g", "daemon off;"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            if httpx.get(url + "/api/health", timeout=2).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    yield url, servers
    proc.terminate()
    proc.wait(10)
    for s in servers:
        s.stop()


def test_nginx_keeps_a_browser_on_one_replica(balanced):
    from tissue_tools.capacity import TabClient

    url, servers = balanced
    first = httpx.get(url + "/")
    assert first.status_code == 200 and "tissue_route" in first.cookies  # the key is handed out

    async def tab(cookie: str) -> TabClient:
        c = TabClient(url + "/", name=cookie)
        await c.connect(headers={"Cookie": f"tissue_route={cookie}"})
        end = time.time() + 30
        while time.time() < end and c.session_id is None:
            await asyncio.sleep(0.1)
        assert c.session_id, (cookie, c.errors, c.types)
        return c

    async def run() -> dict[str, list[str]]:
        placed: dict[str, list[str]] = {}
        for key in ("alice", "bob", "carol", "dave", "erin", "frank"):
            tabs = [await tab(key), await tab(key)]  # two tabs of one browser
            for c in tabs:
                # the REST call that addresses this tab's session reaches the same replica
                r = httpx.get(f"{url}/api/sessions/{c.session_id}/state",
                              cookies={"tissue_route": key}, timeout=20)
                assert r.status_code == 200, (key, r.status_code, r.text[:200])
            placed[key] = [c.session_id for c in tabs]
            for c in tabs:
                await c.close()
        return placed

    placed = asyncio.run(run())
    where: dict[str, set[int]] = {}
    for i, s in enumerate(servers):
        ids = {e["id"] for e in httpx.get(s.api_url + "api/sessions").json()}
        for key, sids in placed.items():
            if set(sids) <= ids:
                where.setdefault(key, set()).add(i)
    assert all(len(where.get(k, ())) == 1 for k in placed), where  # each browser: one replica
    assert {next(iter(v)) for v in where.values()} == {0, 1}, where  # and both replicas used
