#!/usr/bin/env python3
"""Latency and load measurements of `freespace serve` for server/README.md (stdlib + wrk).

  python3 tests/browser/load.py [--duration 60] [--clients 16] [--single 30]

1. writes the generated 640x480 fixture scene and the fixture segmenter (cargo test ... --ignored);
2. starts the server (default models + the fixture segmenter) on 127.0.0.1:18080;
3. single client: POST /segment method=auto and method=model, N requests each: client p50/p99,
   and the server's own split (label stages vs worker vs whole request) = HTTP overhead;
4. wrk: --clients connections for --duration s (zero non-2xx expected), throughput, p99, peak RSS;
5. overload: a server with --workers 1 --queue 2 under 32 connections: 503s, bounded RSS.
Only 127.0.0.1 is contacted.
"""
import argparse, http.client, json, os, re, subprocess, sys, tempfile, time, uuid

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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=int, default=60)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--single", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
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
