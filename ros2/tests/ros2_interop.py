#!/usr/bin/env python3
"""The other side of ros2/tests/interop.rs: an independent DDS implementation (Eclipse Cyclone
DDS, PyPI `cyclonedds`) talking to the freespace ROS 2 node with the ROS 2 wire types.

  --check                       exit 0 when cyclonedds imports, 3 when it does not
  --plan PLAN.json --out DIR    run the plan, write DIR/result.json and DIR/mask_<i>.bin
  --stream STREAM.json          publish one frame at a fixed rate with increasing stamps for a
                                while, count the masks that come back, print a JSON summary
                                (the measurement in ros2/README.md)

The plan (written by the Rust test) lists topics and steps. A step publishes messages; a step
with `"await": i` republishes every 0.5 s until the mask stamped like good frame i arrives (best
effort input may lose the first frames before discovery completes). The run fails after the
plan's `timeout_s`. Received masks are written raw (`data` bytes) with their headers; the
latched LabelInfo is read by a transient-local reader. With `grid_topic` the occupancy grids are
read too (header, info, value counts, `data` written as signed bytes); with `diagnostics_topic`
every DiagnosticArray (the last 50), and the script listens `linger_s` more at the end so the
periodic diagnostics catch up with the last frame. A message of kind `camera_info` publishes a
`sensor_msgs/CameraInfo` (`k` from the plan).
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ros2_types  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--plan")
    ap.add_argument("--out")
    ap.add_argument("--stream")
    a = ap.parse_args()
    if a.check:
        sys.exit(ros2_types.check())

    t = ros2_types.load()
    Policy, Qos, DomainParticipant, DataWriter, DataReader, Topic, duration = (
        t.Policy, t.Qos, t.DomainParticipant, t.DataWriter, t.DataReader, t.Topic, t.duration)
    Time, Header, Image, CompressedImage, LabelInfo, OccupancyGrid, DiagnosticArray, CameraInfo = (
        t.Time, t.Header, t.Image, t.CompressedImage, t.LabelInfo, t.OccupancyGrid, t.DiagnosticArray, t.CameraInfo)

    plan = json.load(open(a.plan or a.stream))
    dp = DomainParticipant(plan["domain"])
    best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile)
    reliable = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10), Policy.Durability.Volatile)
    latched = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(1), Policy.Durability.TransientLocal)

    def dds(name):
        return "rt" + name

    if a.stream:
        f = plan["frame"]
        w = DataWriter(dp, Topic(dp, dds(f["topic"]), Image), qos=best_effort)
        r = DataReader(dp, Topic(dp, dds(plan["mask_topic"]), Image), qos=reliable)
        data = open(f["file"], "rb").read()
        period = 1.0 / plan["rate_hz"]
        t0 = time.time()
        sent = got = 0
        first = last = None
        while time.time() - t0 < plan["seconds"]:
            t = time.time()
            ns = int(t * 1e9)
            w.write(Image(header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="cam"),
                          height=f["height"], width=f["width"], encoding="rgb8", step=f["width"] * 3, data=data))
            sent += 1
            while True:
                n = len(r.take(N=100))
                if n:
                    got += n
                    last = time.time()
                    first = first or last
                if time.time() >= t + period:
                    break
                time.sleep(0.002)
        rate = (got - 1) / (last - first) if got > 1 else 0.0
        print(json.dumps({"sent": sent, "sent_hz": sent / plan["seconds"], "masks": got, "mask_hz": rate}))
        return

    os.makedirs(a.out, exist_ok=True)
    writers = {}

    def writer(topic, kind):
        if topic not in writers:
            ty = {"compressed": CompressedImage, "camera_info": CameraInfo}.get(kind, Image)
            t = Topic(dp, dds(topic), ty)
            writers[topic] = DataWriter(dp, t, qos=best_effort)
        return writers[topic]

    mask_reader = DataReader(dp, Topic(dp, dds(plan["mask_topic"]), Image), qos=reliable)
    info_reader = DataReader(dp, Topic(dp, dds(plan["label_info_topic"]), LabelInfo), qos=latched)
    grid_reader = DataReader(dp, Topic(dp, dds(plan["grid_topic"]), OccupancyGrid), qos=reliable) if plan.get("grid_topic") else None
    diag_reader = (DataReader(dp, Topic(dp, dds(plan["diagnostics_topic"]), DiagnosticArray), qos=reliable)
                   if plan.get("diagnostics_topic") else None)

    def message(m):
        h = Header(stamp=Time(sec=m["sec"], nanosec=m["nanosec"]), frame_id=m.get("frame_id", ""))
        data = open(m["file"], "rb").read() if m.get("file") else b""
        if "truncate" in m:
            data = data[: m["truncate"]]
        if m["kind"] == "compressed":
            return CompressedImage(header=h, format=m.get("format", "jpeg"), data=data)
        if m["kind"] == "camera_info":
            return CameraInfo(header=h, height=m["height"], width=m["width"], distortion_model="plumb_bob",
                              d=[0.0] * 5, k=[float(v) for v in m["k"]], r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                              p=[float(m["k"][i // 4 * 3 + i % 4]) if i % 4 < 3 else 0.0 for i in range(12)])
        return Image(header=h, height=m["height"], width=m["width"], encoding=m["encoding"],
                     is_bigendian=0, step=m["step"], data=data)

    masks = {}
    label_infos = []
    grids = {}
    diagnostics = []

    def drain():
        for s in mask_reader.take(N=100):
            key = (s.header.stamp.sec, s.header.stamp.nanosec)
            if key not in masks:
                i = len(masks)
                path = os.path.join(a.out, f"mask_{i}.bin")
                with open(path, "wb") as f:
                    f.write(bytes(s.data))
                masks[key] = {"sec": key[0], "nanosec": key[1], "frame_id": s.header.frame_id,
                              "width": s.width, "height": s.height, "encoding": s.encoding,
                              "is_bigendian": s.is_bigendian, "step": s.step, "file": path}
        for s in info_reader.take(N=10):
            label_infos.append({"sec": s.header.stamp.sec, "frame_id": s.header.frame_id,
                                "class_map": [[c.class_id, c.class_name] for c in s.class_map],
                                "threshold": s.threshold})
        for s in (grid_reader.take(N=100) if grid_reader else []):
            key = (s.header.stamp.sec, s.header.stamp.nanosec)
            if key not in grids:
                path = os.path.join(a.out, f"grid_{len(grids)}.bin")
                values = list(s.data)
                with open(path, "wb") as f:
                    f.write(bytes(v & 0xFF for v in values))
                i, o, q = s.info, s.info.origin.position, s.info.origin.orientation
                grids[key] = {"sec": key[0], "nanosec": key[1], "frame_id": s.header.frame_id,
                              "map_load_time": [i.map_load_time.sec, i.map_load_time.nanosec],
                              "resolution": i.resolution, "width": i.width, "height": i.height,
                              "origin": [o.x, o.y, o.z], "orientation": [q.x, q.y, q.z, q.w],
                              "len": len(values), "counts": {str(v): values.count(v) for v in sorted(set(values))},
                              "file": path}
        for s in (diag_reader.take(N=100) if diag_reader else []):
            diagnostics.append({"sec": s.header.stamp.sec, "status": [
                {"level": st.level, "name": st.name, "message": st.message, "hardware_id": st.hardware_id,
                 "values": {kv.key: kv.value for kv in st.values}} for st in s.status]})
            del diagnostics[:-50]

    deadline = time.time() + plan["timeout_s"]
    for step in plan["steps"]:
        msgs = [message(m) for m in step["messages"]]
        want = step.get("await")
        while True:
            for m, spec in zip(msgs, step["messages"]):
                writer(spec["topic"], spec["kind"]).write(m)
                time.sleep(step.get("gap_s", 0.0))
            if want is None:
                break
            t_next = time.time() + 0.5
            while time.time() < t_next:
                drain()
                if (want["sec"], want["nanosec"]) in masks:
                    break
                time.sleep(0.01)
            if (want["sec"], want["nanosec"]) in masks:
                break
            if time.time() > deadline:
                print(f"timed out waiting for the mask of stamp {want}", file=sys.stderr)
                break
        if time.time() > deadline:
            break
    t_end = time.time() + 5
    while not label_infos and time.time() < t_end:
        drain()
        time.sleep(0.05)
    t_end = time.time() + plan.get("linger_s", 0.0)
    while time.time() < t_end:
        drain()
        time.sleep(0.05)
    drain()
    json.dump({"masks": list(masks.values()), "label_info": label_infos, "grids": list(grids.values()),
               "diagnostics": diagnostics},
              open(os.path.join(a.out, "result.json"), "w"), indent=1)


if __name__ == "__main__":
    main()
