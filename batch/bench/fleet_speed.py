"""Fleet-scale throughput of `freespace label`: local files vs the loopback S3 server
(batch/tests/s3_server.py, moto), and one shard vs two concurrent shards.

    python3 batch/bench/fleet_speed.py PHOTOS_DIR [--bin target/release/freespace] [--models DIR]
        [--jobs 1] [--repeat 2]

Every run labels every photo of PHOTOS_DIR into a fresh output (nothing skipped); frames/s is
photos / wall time of the whole command (model loading, listing, transfers included). Prints a
Markdown table and the load average before and after.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("photos")
    ap.add_argument("--bin", default="target/release/freespace")
    ap.add_argument("--models", default=None)
    ap.add_argument("--jobs", default="1")
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    names = sorted(n for n in os.listdir(a.photos) if n.lower().endswith((".png", ".jpg", ".jpeg")))
    server = subprocess.Popen([sys.executable, os.path.join(HERE, "..", "tests", "s3_server.py")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        info = json.loads(server.stdout.readline())
        if "skip" in info:
            sys.exit(info["skip"])
        env = dict(os.environ, AWS_ACCESS_KEY_ID=info["key"], AWS_SECRET_ACCESS_KEY=info["secret"], AWS_ENDPOINT=info["endpoint"], AWS_ALLOW_HTTP="true", AWS_REGION="us-east-1")
        for v in ["FREESPACE_SHARD", "FREESPACE_SHARD_COUNT", "SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"]:
            env.pop(v, None)
        import boto3

        s3 = boto3.client("s3", endpoint_url=info["endpoint"], region_name="us-east-1", aws_access_key_id=info["key"], aws_secret_access_key=info["secret"])
        for n in names:
            s3.upload_file(os.path.join(a.photos, n), info["bucket"], f"photos/{n}")
        tmp = tempfile.mkdtemp(prefix="fleet-speed-")
        common = ["--jobs", a.jobs] + (["--models", a.models] if a.models else [])
        run_no = [0]

        def run(source: str, remote_out: bool, shards: int) -> tuple[float, float]:
            run_no[0] += 1
            server_cpu = cpu_s(server.pid)
            out = f"s3://{info['bucket']}/out-{run_no[0]}" if remote_out else os.path.join(tmp, f"out-{run_no[0]}")
            t = time.monotonic()
            procs = [
                subprocess.Popen([a.bin, "label", source, "--out", out, *common] + (["--shard", f"{i}/{shards}"] if shards > 1 else []), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
                for i in range(shards)
            ]
            for p in procs:
                _, err = p.communicate()
                if p.returncode != 0:
                    sys.exit(f"label failed ({p.returncode}): {err.decode()[-2000:]}")
            return len(names) / (time.monotonic() - t), cpu_s(server.pid) - server_cpu

        print(f"load average before: {os.getloadavg()}", flush=True)
        rows = []
        for label, source, remote, shards in [
            ("local files → local folder, 1 process", a.photos, False, 1),
            ("s3:// → s3:// (loopback moto), 1 process", f"s3://{info['bucket']}/photos", True, 1),
            ("local files → local folder, 2 concurrent shards", a.photos, False, 2),
            ("s3:// → s3:// (loopback moto), 2 concurrent shards", f"s3://{info['bucket']}/photos", True, 2),
        ]:
            runs = [run(source, remote, shards) for _ in range(a.repeat)]
            fps = [r[0] for r in runs]
            rows.append((label, fps, [r[1] for r in runs]))
            print(f"{label}: " + ", ".join(f"{f:.2f}" for f in fps) + " frames/s; S3 server CPU " + ", ".join(f"{r[1]:.1f}" for r in runs) + " s", flush=True)
        print(f"load average after: {os.getloadavg()}")
        print(f"\n| {len(names)} photos, --jobs {a.jobs} per process | frames/s (each run) | S3 server CPU s (each run) |\n|---|---|---|")
        for label, fps, cpu in rows:
            print(f"| {label} | {' / '.join(f'{f:.2f}' for f in fps)} | {' / '.join(f'{c:.1f}' for c in cpu)} |")
    finally:
        server.stdin.close()
        server.kill()
        server.wait()


if __name__ == "__main__":
    main()
