#!/usr/bin/env python3
"""Latency and load measurements of `freespace serve` for server/README.md (stdlib + wrk).

  python3 tests/browser/load.py [--duration 60] [--clients 16] [--single 30]

1. writes the generated 640x480 fixture scene and the fixture segmenter (cargo test ... --ignored);
2. starts the server (default models + the fixture segmenter) on 127.0.0.1:18080;
3. single client: POST /segment method=auto and method=model, N requests each: client p50/p99,
   and the server's own split (label stages vs worker vs whole request) = HTTP overhead;
4. wrk: --clients connections for --duration s (zero non-2xx expected), throughput, p99, peak RSS;
5. overload: a server with --workers 1 --queue 2 under 32 connections: 503s, bounded RSS.

  python3 tests/browser/load.py --replicas 1,2,3 [--duration 30] [--clients 16]

instead runs the replicas measurement: for each count, that many servers (--workers each) behind
HAProxy (Debian's `haproxy`, leastconn, health checks on GET /readyz, `retries` + `redispatch`),
wrk through the balancer: throughput, p50/p99, non-2xx, requests per replica (their own
/metrics), peak RSS per replica, distinct request ids across replicas; then one replica with
--workers 1 --queue 1 behind the balancer under 8 concurrent clients: the 503s keep their
Retry-After and x-request-id through it. Writes tests/browser/out/load/replicas.json.
Only 127.0.0.1 is contacted.
"""
import argparse, http.client, json, os, re, socket, subprocess, sys, tempfile, time, uuid

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "../.."))
BIN = os.environ.get("FREESPACE_BIN", os.path.join(REPO, "target/release/freespace"))
OUT = os.path.join(REPO, "tests/browser/out/load")
MODELS = os.environ.get("FREESPACE_MODELS", os.path.join(REPO, "models"))


def multipart(fields):
    b = "loadBoundary" + uuid.uuid4().hex
    body = b""
    for name, val in fields:
        body += f"--{b}\r\n".encode()
        if isinstance(val, bytes):
            body += f'Content-Disposition: form-data; name="{name}"; filename="{name}.png"\r\nContent-Type: image/png\r\n\r\n'.encode() + val
        else:
            body += f'Content-Disposition: form-data; name="{name}"\r\n\r\n{val}'.encode()
        body += b"\r\n"
    body += f"--{b}--\r\n".encode()
    return body, f"multipart/form-data; boundary={b}"


def start(port, models, extra):
    p = subprocess.Popen([BIN, "serve", "--addr", f"127.0.0.1:{port}", "--models", models, *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env={**os.environ, "RUST_LOG": "warn"})
    p.stdout.readline()
    for _ in range(600):
        try:
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            c.request("GET", "/readyz")
            if c.getresponse().status == 200:
                return p
        except OSError:
            pass
        time.sleep(0.1)
    raise SystemExit("server not ready")


def rss_kb(pid, key):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1])
    return 0


def pct(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(round(q * (len(v) - 1))))]


def single(port, body, ctype, n):
    lat, label, worker, total = [], [], [], []
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    for i in range(n + 2):
        t0 = time.perf_counter()
        c.request("POST", "/segment", body=body, headers={"Content-Type": ctype})
        r = c.getresponse()
        data = r.read()
        dt = (time.perf_counter() - t0) * 1e3
        if r.status != 200:
            raise SystemExit(f"status {r.status}: {data[:300]!r}")
        if i < 2:
            continue  # warm-up
        t = json.loads(data)["timings_ms"]
        lat.append(dt)
        label.append(sum(t[k] for k in ("resize_ms", "depth_ms", "semantic_ms", "features_ms", "pipeline_ms", "segmenter_ms", "upsample_ms")))
        worker.append(t["worker_ms"])
        total.append(t["total_ms"])
    return {"n": n, "client_p50": pct(lat, .5), "client_p99": pct(lat, .99), "label_p50": pct(label, .5),
            "worker_p50": pct(worker, .5), "handler_p50": pct(total, .5),
            "http_overhead_p50": pct([a - b for a, b in zip(lat, label)], .5)}


def wrk(port, body, ctype, clients, duration):
    os.makedirs(OUT, exist_ok=True)
    bpath = os.path.join(OUT, "body.bin")
    with open(bpath, "wb") as f:
        f.write(body)
    lua = os.path.join(OUT, "post.lua")
    with open(lua, "w") as f:
        f.write(f'''local f = io.open("{bpath}", "rb"); wrk.body = f:read("*a"); f:close()
wrk.method = "POST"; wrk.headers["Content-Type"] = "{ctype}"
local codes = {{}}
function response(status, headers, body) codes[status] = (codes[status] or 0) + 1 end
function done(summary, latency, requests)
  io.write(string.format("P50_MS %.1f\\nP99_MS %.1f\\nREQUESTS %d\\nERRORS %d\\n", latency:percentile(50)/1000, latency:percentile(99)/1000,
    summary.requests, summary.errors.connect + summary.errors.read + summary.errors.write + summary.errors.timeout + summary.errors.status))
end
''')
    out = subprocess.run(["wrk", "-t", "2", "-c", str(clients), "-d", f"{duration}s", "--timeout", "120s", "--latency", "-s", lua,
                          f"http://127.0.0.1:{port}/segment"], capture_output=True, text=True, timeout=duration + 180).stdout
    g = lambda k: float(re.search(rf"{k} ([0-9.]+)", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    return {"requests": int(g("REQUESTS")), "rps": g("REQUESTS") / duration, "p50_ms": g("P50_MS"), "p99_ms": g("P99_MS"),
            "errors": int(g("ERRORS")), "non2xx": int(non2xx.group(1)) if non2xx else 0, "raw": out}


def metric(port, name):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request("GET", "/metrics")
    text = c.getresponse().read().decode()
    return {m.group(1): float(m.group(2)) for m in re.finditer(rf"^{name}(\S*) (\S+)$", text, re.M)}


HAPROXY_PORT = 18089


def haproxy(ports):
    """HAProxy in front of 127.0.0.1:ports, on HAPROXY_PORT; returns the process once every
    backend passes its /readyz check (the stats socket says so)."""
    os.makedirs(OUT, exist_ok=True)
    cfg = os.path.join(OUT, "haproxy.cfg")
    sock = os.path.join(OUT, "haproxy.sock")
    servers = "\n".join(f"    server r{i} 127.0.0.1:{p} check inter 1s fall 2 rise 1" for i, p in enumerate(ports))
    with open(cfg, "w") as f:
        f.write(f"""global
    maxconn 4096
    stats socket {sock} mode 600 level admin
defaults
    mode http
    timeout connect 5s
    timeout client 180s
    timeout server 180s
    retries 2
    option redispatch
frontend fe
    bind 127.0.0.1:{HAPROXY_PORT}
    default_backend replicas
backend replicas
    balance leastconn
    option httpchk
    http-check send meth GET uri /readyz
    http-check expect status 200
{servers}
""")
    subprocess.run(["haproxy", "-c", "-q", "-f", cfg], check=True)
    p = subprocess.Popen(["haproxy", "-db", "-f", cfg], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while True:
        out = ""
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as u:
                u.connect(sock); u.sendall(b"show stat\n")
                while chunk := u.recv(65536):
                    out += chunk.decode()
        except OSError:
            pass
        up = [l for l in out.splitlines() if l.startswith("replicas,r") and ",UP," in l]
        if len(up) == len(ports):
            return p
        if p.poll() is not None or time.time() - t0 > 120:
            p.kill()
            raise SystemExit(f"haproxy: {len(up)} of {len(ports)} backends up after {time.time() - t0:.0f} s:\n{out}")
        time.sleep(0.2)


def request_ids(port, body, ctype, n):
    ids = []
    for _ in range(n):
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
        c.request("GET", "/healthz")
        r = c.getresponse(); r.read()
        ids.append(r.getheader("x-request-id"))
    return ids


def overload_through_lb(models, body, ctype, lb=True):
    """One replica, --workers 1 --queue 1, behind HAProxy (or not, for comparison); 8 concurrent
    clients x 3 requests. A client still sending its upload when the 503 comes may see the
    connection closed instead (the server refuses without reading the body), with or without the
    balancer: counted as `closed_before_read`."""
    import threading
    srv = start(18101, models, ["--workers", "1", "--queue", "1"])
    proxy = haproxy([18101]) if lb else None
    port = HAPROXY_PORT if lb else 18101
    got, closed = [], []
    def client():
        for _ in range(3):
            try:
                c = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
                c.request("POST", "/segment", body=body, headers={"Content-Type": ctype})
                r = c.getresponse(); r.read()
                got.append((r.status, r.getheader("retry-after"), r.getheader("x-request-id")))
            except (ConnectionError, http.client.RemoteDisconnected) as e:
                closed.append(type(e).__name__)
    try:
        ts = [threading.Thread(target=client) for _ in range(8)]
        for t in ts: t.start()
        for t in ts: t.join()
    finally:
        if proxy:
            proxy.terminate(); proxy.wait()
        srv.terminate(); srv.wait()
    s503 = [g for g in got if g[0] == 503]
    return {"through": "haproxy" if lb else "direct", "responses": len(got), "closed_before_read": len(closed),
            "status": {str(k): sum(1 for g in got if g[0] == k) for k in sorted({g[0] for g in got})},
            "503_with_retry_after": sum(1 for g in s503 if g[1]), "503_with_request_id": sum(1 for g in s503 if g[2])}


def replicas(counts, models, photo, a):
    res = {"cpus": os.cpu_count(), "workers_per_replica": a.workers, "clients": a.clients, "duration_s": a.duration,
           "load_average_before": os.getloadavg(), "haproxy": subprocess.run(["haproxy", "-v"], capture_output=True, text=True).stdout.splitlines()[0]}
    body, ct = multipart([("image", photo), ("method", "auto")])
    for n in counts:
        ports = [18091 + i for i in range(n)]
        srvs = [start(p, models, ["--workers", str(a.workers), "--queue", "16"]) for p in ports]
        lb = None
        try:
            lb = haproxy(ports)
            ids = request_ids(HAPROXY_PORT, body, ct, 6 * n)
            w = wrk(HAPROXY_PORT, body, ct, a.clients, a.duration)
            r = {k: v for k, v in w.items() if k != "raw"}
            r["per_replica_segment_requests"] = [sum(v for k, v in metric(p, "freespace_requests_total").items() if 'route="/segment"' in k) for p in ports]
            r["per_replica_peak_rss_mb"] = [rss_kb(s.pid, "VmHWM") / 1024 for s in srvs]
            r["request_ids_distinct"] = f"{len(set(ids))} of {len(ids)}"
            r["request_id_tags"] = sorted({i.split("-")[0] for i in ids if i})
            r["load_average_after"] = os.getloadavg()
        finally:
            if lb:
                lb.terminate(); lb.wait()
            for s in srvs:
                s.terminate(); s.wait()
        res[f"replicas_{n}"] = r
        print(f"replicas {n}", json.dumps(r), flush=True)
    for lb in (True, False):
        o = overload_through_lb(models, body, ct, lb)
        res[f"overload_{o['through']}"] = o
        print("overload", json.dumps(o), flush=True)
    with open(os.path.join(OUT, "replicas.json"), "w") as f:
        json.dump(res, f, indent=2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=int, default=60)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--single", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--replicas", help="comma-separated replica counts behind HAProxy (e.g. 1,2,3): the replicas measurement only")
    a = ap.parse_args()
    fix = os.path.join(OUT, "fixtures")
    subprocess.run(["cargo", "test", "--release", "-q", "-p", "freespace-cli", "--test", "http", "--", "--ignored", "write_"],
                   cwd=REPO, env={**os.environ, "FREESPACE_FIXTURE_DIR": fix}, check=True, capture_output=True)
    models = os.path.join(OUT, "models")
    os.makedirs(models, exist_ok=True)
    for m in os.listdir(MODELS):
        if not os.path.exists(os.path.join(models, m)):
            os.symlink(os.path.join(MODELS, m), os.path.join(models, m))
    if not os.path.exists(os.path.join(models, "fixture_segmenter")):
        os.symlink(os.path.join(fix, "fixture_segmenter"), os.path.join(models, "fixture_segmenter"))
    photo = open(os.path.join(fix, "room.png"), "rb").read()
    if a.replicas:
        return replicas([int(n) for n in a.replicas.split(",")], models, photo, a)
    res = {"cpus": os.cpu_count(), "workers": a.workers}
    srv = start(18080, models, ["--workers", str(a.workers), "--queue", "16"])
    try:
        for method in ("auto", "model"):
            body, ct = multipart([("image", photo), ("method", method), ("include_depth", "false")])
            res[f"single_{method}"] = single(18080, body, ct, a.single)
            print(method, json.dumps(res[f"single_{method}"]), flush=True)
        body, ct = multipart([("image", photo), ("method", "auto")])
        base_rss = rss_kb(srv.pid, "VmRSS")
        w = wrk(18080, body, ct, a.clients, a.duration)
        res["load"] = {k: v for k, v in w.items() if k != "raw"}
        res["load"]["rss_before_mb"] = base_rss / 1024
        res["load"]["peak_rss_mb"] = rss_kb(srv.pid, "VmHWM") / 1024
        res["load"]["status_counts"] = metric(18080, "freespace_requests_total")
        print("load", json.dumps(res["load"]), flush=True)
    finally:
        srv.terminate(); srv.wait()
    srv = start(18081, models, ["--workers", "1", "--queue", "2"])
    try:
        w = wrk(18081, body, ct, 32, min(a.duration, 20))
        res["overload"] = {k: v for k, v in w.items() if k != "raw"}
        res["overload"]["peak_rss_mb"] = rss_kb(srv.pid, "VmHWM") / 1024
        res["overload"]["status_counts"] = metric(18081, "freespace_requests_total")
        res["overload"]["rejected"] = metric(18081, "freespace_rejected_total")
        print("overload", json.dumps(res["overload"]), flush=True)
    finally:
        srv.terminate(); srv.wait()
    with open(os.path.join(OUT, "results.json"), "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
