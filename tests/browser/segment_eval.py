#!/usr/bin/env python3
"""Mean IoU of a running `freespace serve` (or the container) through POST /segment.

  python3 tests/browser/segment_eval.py --url http://127.0.0.1:8080 \
      --images ../shared/data/hospital/images --masks ../shared/data/hospital/masks [--list val.txt]

Every photo is posted with its ground-truth mask as `label` (0 = not free, non-zero = free);
the server's own IoU (`metrics.iou`) is collected. Prints one line per photo and the mean, and
the server's `/readyz` (which models it ran). Standard library only; talks to --url only.
"""
import argparse, http.client, json, os, sys, urllib.parse, uuid


def multipart(fields):
    b = "evalBoundary" + uuid.uuid4().hex
    body = b""
    for name, val, filename in fields:
        body += f"--{b}\r\n".encode()
        if filename:
            body += (f'Content-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
                     "Content-Type: application/octet-stream\r\n\r\n").encode() + val
        else:
            body += f'Content-Disposition: form-data; name="{name}"\r\n\r\n{val}'.encode()
        body += b"\r\n"
    body += f"--{b}--\r\n".encode()
    return body, f"multipart/form-data; boundary={b}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    ap.add_argument("--images", required=True)
    ap.add_argument("--masks", required=True)
    ap.add_argument("--list", help="only the stems listed in this file (one per line)")
    ap.add_argument("--method", default="auto", choices=["auto", "model"])
    ap.add_argument("--timeout", type=float, default=300)
    a = ap.parse_args()
    u = urllib.parse.urlparse(a.url)
    conn = lambda: http.client.HTTPConnection(u.hostname, u.port or 80, timeout=a.timeout)
    c = conn()
    c.request("GET", "/readyz")
    print("readyz:", c.getresponse().read().decode().strip())
    stems = sorted(os.path.splitext(f)[0] for f in os.listdir(a.images) if f.lower().endswith((".png", ".jpg", ".jpeg")))
    if a.list:
        keep = {l.strip() for l in open(a.list) if l.strip()}
        stems = [s for s in stems if s in keep]
    ious = []
    for s in stems:
        img = next(os.path.join(a.images, s + e) for e in (".png", ".jpg", ".jpeg") if os.path.exists(os.path.join(a.images, s + e)))
        gt = os.path.join(a.masks, s + ".png")
        body, ctype = multipart([("image", open(img, "rb").read(), os.path.basename(img)),
                                 ("label", open(gt, "rb").read(), s + "_label.png"),
                                 ("method", a.method, None), ("include_depth", "false", None)])
        c = conn()
        c.request("POST", "/segment", body, {"Content-Type": ctype, "Accept": "application/json"})
        r = c.getresponse()
        j = json.loads(r.read())
        if r.status != 200 or not j.get("metrics") or j["metrics"].get("iou") is None:
            print(f"{s}: HTTP {r.status} {json.dumps(j)[:200]}", file=sys.stderr)
            sys.exit(1)
        ious.append(j["metrics"]["iou"])
        print(f"{s}: IoU {ious[-1]:.4f}")
    print(f"mean IoU over {len(ious)} photos: {sum(ious) / max(len(ious), 1):.4f}")


if __name__ == "__main__":
    main()
