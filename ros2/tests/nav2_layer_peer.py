#!/usr/bin/env python3
"""An independent peer that consumes `freespace ros2` as Nav2's semantic segmentation layer does
(kiwicampus `semantic_segmentation_layer`): Eclipse Cyclone DDS (PyPI `cyclonedds`), no ROS.

It joins after the node has started, waits for the latched `vision_msgs/LabelInfo` (reliable,
transient local), publishes the plan's camera frames (RGB, optional depth and CameraInfo, and
optionally a `/tf_static` TFMessage, transient local), and joins `~/mask`, `~/confidence` and
`~/points` on their exact header stamps, as the layer's exact-time synchroniser does. For every
joined triple it checks what the layer relies on and writes the findings to result.json:

- mask and confidence `mono8`, step = width, data = width × height; the cloud organized with
  the same width × height; fields x, y, z at offsets 0, 4, 8, datatype 7 (FLOAT32), count 1;
  point_step ≥ 12, row_step = point_step × width, data = row_step × height, little-endian;
  `is_dense` false when any point is NaN;
- every mask value is a class id of LabelInfo (≤ 254);
- no point beyond `max_range_m`; points are finite or all-NaN (no half-NaN points);
- the free pixels' points lie on the floor the test knows (`floor`: unit normal n and offset d
  in the camera's optical frame, n·p + d = 0): the fraction within `floor_tolerance_m`;
- with a frame's `truth` (the scene's exact floor mask and depth at the output size): the
  fraction of the true floor's points on the floor, and the depth error of the not-free points.

`--check` exits 0 when cyclonedds imports. The plan is JSON (see nav2_layer.rs).
"""

import argparse
import json
import math
import os
import struct
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ros2_types  # noqa: E402


def inspect(mask, conf, cloud, label_ids, plan, truth):
    """The layer's checks on one joined triple; returns a dict of findings."""
    w, h = mask.width, mask.height
    r = {"sec": mask.header.stamp.sec, "nanosec": mask.header.stamp.nanosec,
         "frame_ids": [mask.header.frame_id, conf.header.frame_id, cloud.header.frame_id],
         "size": {"mask": [w, h], "confidence": [conf.width, conf.height], "points": [cloud.width, cloud.height]},
         "errors": []}
    err = r["errors"].append
    if (conf.width, conf.height) != (w, h) or (cloud.width, cloud.height) != (w, h):
        err(f"width x height differ: mask {w}x{h}, confidence {conf.width}x{conf.height}, points {cloud.width}x{cloud.height}")
    for name, img in (("mask", mask), ("confidence", conf)):
        if img.encoding != "mono8":
            err(f"{name} encoding {img.encoding!r}, not mono8")
        if img.step != img.width or len(img.data) != img.width * img.height:
            err(f"{name} step {img.step} / data {len(img.data)} for {img.width}x{img.height} mono8")
    fields = {f.name: (f.offset, f.datatype, f.count) for f in cloud.fields}
    r["fields"] = fields
    for i, name in enumerate("xyz"):
        if fields.get(name) != (4 * i, 7, 1):
            err(f"field {name}: {fields.get(name)}, expected offset {4 * i}, datatype 7 (FLOAT32), count 1")
    step = cloud.point_step
    r["point_step"], r["row_step"], r["is_dense"] = step, cloud.row_step, bool(cloud.is_dense)
    if step < 12 or cloud.row_step != step * cloud.width or len(cloud.data) != cloud.row_step * cloud.height:
        err(f"point_step {step}, row_step {cloud.row_step}, data {len(cloud.data)} for {cloud.width}x{cloud.height}")
    if cloud.is_bigendian:
        err("big-endian cloud")
    values = set(bytes(mask.data))
    r["mask_values"] = sorted(values)
    if not values <= set(label_ids):
        err(f"mask values {sorted(values - set(label_ids))} are not LabelInfo class ids {sorted(label_ids)}")
    if r["errors"]:
        return r
    data = bytes(cloud.data)
    mdata = bytes(mask.data)
    if plan.get("dump_dir"):
        # The joined triple as files, for a failing test to look at.
        stem = os.path.join(plan["dump_dir"], f"{r['sec']}_{r['nanosec']}")
        for ext, b in (("mask", mdata), ("confidence", bytes(conf.data)), ("points", data)):
            open(f"{stem}.{ext}", "wb").write(b)
    cdata = bytes(conf.data)
    n, d = plan["floor"]["normal"], plan["floor"]["d"]
    tol = plan.get("floor_tolerance_m", 0.05)
    max_range = plan["max_range_m"]
    free_id = plan.get("free_id", 1)
    nan = finite = half = beyond = 0
    free_pts = on_floor = 0
    residuals = []
    conf_own = []
    for k in range(w * h):
        x, y, z = struct.unpack_from("<fff", data, k * step)
        fin = [math.isfinite(v) for v in (x, y, z)]
        if not any(fin):
            nan += 1
        elif not all(fin):
            half += 1
        else:
            finite += 1
            if math.sqrt(x * x + y * y + z * z) > max_range + 1e-3:
                beyond += 1
            if mdata[k] == free_id:
                free_pts += 1
                res = abs(n[0] * x + n[1] * y + n[2] * z + d)
                residuals.append(res)
                if res <= tol:
                    on_floor += 1
        conf_own.append(cdata[k])
    if truth:
        # The scene's exact floor mask and depth (camera z, metres) at the output size: the
        # truth floor's points on the floor, the depth error of the other pixels' points.
        tmask = open(truth["floor"], "rb").read()
        tz = struct.unpack(f"<{w * h}f", open(truth["depth"], "rb").read())
        floor_pts = floor_ok = 0
        rel = []
        for k in range(w * h):
            x, y, z = struct.unpack_from("<fff", data, k * step)
            if not math.isfinite(z):
                continue
            if tmask[k]:
                floor_pts += 1
                if abs(n[0] * x + n[1] * y + n[2] * z + d) <= tol:
                    floor_ok += 1
            elif mdata[k] != free_id and tz[k] > 0:
                rel.append(abs(z - tz[k]) / tz[k])
        rel.sort()
        r.update({"truth_floor_points": floor_pts,
                  "truth_floor_on_floor_fraction": floor_ok / floor_pts if floor_pts else None,
                  "not_free_depth_rel_error_p50": rel[len(rel) // 2] if rel else None,
                  "not_free_points": len(rel)})
    residuals.sort()
    r.update({"points_nan": nan, "points_finite": finite, "points_half_nan": half, "points_beyond_range": beyond,
              "free_pixels": mdata.count(bytes([free_id])), "free_points": free_pts,
              "free_on_floor": on_floor, "free_on_floor_fraction": on_floor / free_pts if free_pts else None,
              "free_residual_p50_m": residuals[len(residuals) // 2] if residuals else None,
              "confidence_min": min(cdata) if cdata else None, "confidence_mean": sum(cdata) / len(cdata) if cdata else None,
              "confidence_below_128": sum(1 for c in cdata if c < 128)})
    if nan and cloud.is_dense:
        err(f"is_dense is true with {nan} NaN points")
    if half:
        err(f"{half} points are partly NaN")
    if beyond:
        err(f"{beyond} points beyond max_range {max_range} m")
    return r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--plan")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.check:
        sys.exit(ros2_types.check())

    t = ros2_types.load()
    Policy, Qos, DomainParticipant, DataWriter, DataReader, Topic, duration = (
        t.Policy, t.Qos, t.DomainParticipant, t.DataWriter, t.DataReader, t.Topic, t.duration)

    plan = json.load(open(a.plan))
    topics = plan["topics"]
    dp = DomainParticipant(plan["domain"])
    best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1), Policy.Durability.Volatile)
    # The layer's subscriptions: rmw_qos_profile_sensor_data with depth 50 (best effort,
    # volatile) for mask, confidence and cloud; reliable, transient local, depth 5 for LabelInfo.
    sensor_data = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(50), Policy.Durability.Volatile)
    latched = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(5), Policy.Durability.TransientLocal)
    tf_qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(100), Policy.Durability.TransientLocal)

    def dds(name):
        return "rt" + name

    # Join late: the node has been up for a while; LabelInfo must still arrive (transient local).
    time.sleep(plan.get("join_after_s", 0.0))
    t0 = time.time()
    info_reader = DataReader(dp, Topic(dp, dds(topics["label_info"]), t.LabelInfo), qos=latched)
    mask_reader = DataReader(dp, Topic(dp, dds(topics["mask"]), t.Image), qos=sensor_data)
    conf_reader = DataReader(dp, Topic(dp, dds(topics["confidence"]), t.Image), qos=sensor_data)
    cloud_reader = DataReader(dp, Topic(dp, dds(topics["points"]), t.PointCloud2), qos=sensor_data)

    label_info = None
    while label_info is None and time.time() - t0 < plan["timeout_s"]:
        for s in info_reader.take(N=10):
            label_info = {"class_map": [[c.class_id, c.class_name] for c in s.class_map], "threshold": s.threshold}
        time.sleep(0.02)
    result = {"label_info": label_info, "label_info_after_s": time.time() - t0, "joined": [], "unjoined": {}}
    if label_info is None:
        json.dump(result, open(os.path.join(a.out, "result.json"), "w"), indent=1)
        return
    label_ids = [c[0] for c in label_info["class_map"]]

    if plan.get("tf_static"):
        tfw = DataWriter(dp, Topic(dp, dds("/tf_static"), t.TFMessage), qos=tf_qos)
        msgs = []
        for tr in plan["tf_static"]:
            q = tr["rotation"]
            msgs.append(t.TransformStamped(
                header=t.Header(stamp=t.Time(sec=0, nanosec=0), frame_id=tr["parent"]), child_frame_id=tr["child"],
                transform=t.Transform(translation=t.Vector3(*[float(v) for v in tr["translation"]]),
                                      rotation=t.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))))
        tfw.write(t.TFMessage(transforms=msgs))

    writers = {}

    def writer(topic, ty):
        if topic not in writers:
            writers[topic] = DataWriter(dp, Topic(dp, dds(topic), ty), qos=best_effort)
        return writers[topic]

    def image(f, sec, nanosec, frame_id):
        return t.Image(header=t.Header(stamp=t.Time(sec=sec, nanosec=nanosec), frame_id=frame_id),
                       height=f["height"], width=f["width"], encoding=f["encoding"], is_bigendian=0,
                       step=f["step"], data=open(f["file"], "rb").read())

    masks, confs, clouds = {}, {}, {}
    truths = {(fr["sec"], fr["nanosec"]): fr["truth"] for fr in plan["frames"] if fr.get("truth")}
    joined = {}

    def drain():
        for reader, store in ((mask_reader, masks), (conf_reader, confs), (cloud_reader, clouds)):
            for s in reader.take(N=100):
                store[(s.header.stamp.sec, s.header.stamp.nanosec)] = s
        for key in list(masks):
            if key in confs and key in clouds and key not in joined:
                joined[key] = inspect(masks.pop(key), confs.pop(key), clouds.pop(key), label_ids, plan, truths.get(key))

    deadline = t0 + plan["timeout_s"]
    # Every input writer matched to the node's reader before the first frame, so that its
    # CameraInfo and depth are there when its image is (a camera driver runs long before).
    needed = [(topics["image"], t.Image)]
    if any(fr.get("camera_info") for fr in plan["frames"]):
        needed.append((topics["camera_info"], t.CameraInfo))
    if any(fr.get("depth") for fr in plan["frames"]):
        needed.append((topics["depth"], t.Image))
    for topic, ty in needed:
        w_ = writer(topic, ty)
        while not w_.get_matched_subscriptions() and time.time() < deadline:
            time.sleep(0.02)
    def send_camera_info(fr):
        ci = fr["camera_info"]
        k = [float(v) for v in ci["k"]]
        writer(topics["camera_info"], t.CameraInfo).write(t.CameraInfo(
            header=t.Header(stamp=t.Time(sec=fr["sec"], nanosec=fr["nanosec"]), frame_id=fr["frame_id"]),
            height=ci["height"], width=ci["width"], distortion_model="plumb_bob", d=[0.0] * 5, k=k,
            r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            p=[k[i // 4 * 3 + i % 4] if i % 4 < 3 else 0.0 for i in range(12)]))

    # The node has the CameraInfo before the first image: its /diagnostics counts it (a
    # condition the node reports, not a pause).
    with_info = [fr for fr in plan["frames"] if fr.get("camera_info")]
    if with_info:
        reliable = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(10), Policy.Durability.Volatile)
        diag = DataReader(dp, Topic(dp, dds(topics.get("diagnostics", "/diagnostics")), t.DiagnosticArray), qos=reliable)
        seen = False
        while not seen and time.time() < deadline:
            send_camera_info(with_info[0])
            for d in diag.take(N=10):
                for st in d.status:
                    v = {kv.key: kv.value for kv in st.values}
                    seen |= int(v.get("camera_info_received", "0")) >= 1
            time.sleep(0.1)
        if not seen:
            print("timed out waiting for /diagnostics to count the CameraInfo", file=sys.stderr)
    for fr in plan["frames"]:
        key = (fr["sec"], fr["nanosec"])
        while key not in joined and time.time() < deadline:
            if fr.get("camera_info"):
                send_camera_info(fr)
            if fr.get("depth"):
                # The node holds the image until its depth arrives (pairing by stamp).
                writer(topics["depth"], t.Image).write(image(fr["depth"], fr["sec"], fr["nanosec"], fr["frame_id"]))
            writer(topics["image"], t.Image).write(image(fr, fr["sec"], fr["nanosec"], fr["frame_id"]))
            t_next = time.time() + 1.0
            while time.time() < t_next and key not in joined:
                drain()
                time.sleep(0.01)
        if key not in joined:
            print(f"timed out joining mask + confidence + points of stamp {key}", file=sys.stderr)
            break
    t_end = time.time() + plan.get("linger_s", 0.5)
    while time.time() < t_end:
        drain()
        time.sleep(0.05)
    result["joined"] = list(joined.values())
    result["unjoined"] = {"mask": len(masks), "confidence": len(confs), "points": len(clouds)}
    json.dump(result, open(os.path.join(a.out, "result.json"), "w"), indent=1)


if __name__ == "__main__":
    main()
