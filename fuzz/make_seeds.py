#!/usr/bin/env python3
"""Writes the seed corpus of the fuzz targets (fuzz/corpus/<target>/), small valid inputs of
every format, taken from the golden fixture (recordings/) and the shared real data where
they are small, or built here. Run from the repository root; the corpus is committed, so this
is only needed when a format changes.

Usage: python3 fuzz/make_seeds.py
"""

import io
import os
import struct
import zlib

from mcap.reader import make_reader
from mcap.writer import Writer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "fuzz", "corpus")
FIXTURE = os.path.join(ROOT, "recordings", "sim-small-seed7-3frames.mcap")
REAL = os.path.join(ROOT, "..", "shared", "realdata")
TOPICS = [
    "stereo_frame", "detections", "frame_features", "camera_pose", "keyframe_update",
    "map_update", "shape_job", "shape_result", "object_update", "health",
]
MAX = 64 << 10  # seeds stay small (libFuzzer's -max_len)


def put(target, name, data):
    d = os.path.join(CORPUS, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def png(width, height, depth, pixels):
    """A minimal PNG: greyscale (colour type 0) of 8 or 16 bits per pixel."""
    def chunk(kind, body):
        c = struct.pack(">I", len(body)) + kind + body
        return c + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    raw = b""
    bpp = depth // 8
    for y in range(height):
        row = pixels[y * width:(y + 1) * width]
        raw += b"\0" + b"".join(v.to_bytes(bpp, "big") for v in row)
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


def fixture_messages():
    out = []
    with open(FIXTURE, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            out.append((schema, channel, message))
    return out


def main():
    msgs = fixture_messages()
    # topics: one small message per topic, the first byte picks the topic.
    seen = set()
    for schema, channel, message in msgs:
        name = channel.topic.lstrip("/")
        if name in TOPICS and name not in seen and len(message.data) < MAX:
            seen.add(name)
            put("topics", name, bytes([TOPICS.index(name)]) + message.data)
    # mcap_reader: a small recording with the fixture's NF-SLAM channels and small messages,
    # finished, cut short, and without summary.
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="nfslam", library="nfslam-record")
    ids = {}
    for schema, channel, message in msgs:
        if channel.topic.startswith("/") and channel.topic[1:] in TOPICS and len(message.data) < 8192:
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(
                    channel.topic, channel.message_encoding, sid, channel.metadata)
            w.add_message(ids[channel.topic], message.log_time, message.data,
                          message.publish_time, message.sequence)
    w.add_metadata("nfslam.run", {"source": "seed", "config": "", "format_version": "1"})
    w.finish()
    data = buf.getvalue()
    put("mcap_reader", "finished.mcap", data)
    put("mcap_reader", "cut.mcap", data[: len(data) * 2 // 3])
    put("mcap_reader", "header-only.mcap", data[:64])
    # kitti_text: calib, poses, times, labels (first byte picks).
    calib = open(os.path.join(REAL, "kitti-06-stereo", "calib.txt"), "rb").read()
    put("kitti_text", "calib", b"\0" + calib)
    poses = open(os.path.join(REAL, "kitti-poses", "07.txt"), "rb").read().splitlines(True)[:8]
    put("kitti_text", "poses", b"\1" + b"".join(poses))
    put("kitti_text", "times", b"\2" + b"0.000000e+00\n1.036000e-01\n2.073000e-01\n")
    put("kitti_text", "labels", b"\3" + b"0 1 Car 0 0 -1.79 296.74 161.75 455.22 292.50 2.00 1.82 "
        b"4.43 -4.55 1.87 13.42 -2.11\n1 2 Pedestrian 0 0 -1.57 710.6 150.2 760.0 280.9 1.73 "
        b"0.6 0.9 2.3 1.6 11.1 -1.4\n")
    # velodyne: four points.
    put("velodyne", "scan.bin", struct.pack("<16f", *[float(i) * 0.5 for i in range(16)]))
    # png: a grey image and a 16-bit instance mask (class 1 car 1000 + id).
    put("png", "grey.png", png(16, 8, 8, [(x * 16 + y) % 256 for y in range(8) for x in range(16)]))
    put("png", "mask.png", png(16, 8, 16, [1001 if 4 <= x < 9 and y > 2 else 0
                                            for y in range(8) for x in range(16)]))
    # mots_txt: two frames (frame track class height width rle).
    put("mots_txt", "two.txt", b"0 1001 1 8 16 O2l0O00\n1 1001 1 8 16 O4l0O00\n0 2002 2 8 16 QPY1\n")
    # box_json: the real pair's boxes.
    put("box_json", "cars.json", open(os.path.join(REAL, "kitti-stereo-pair", "cars.json"), "rb").read())
    # launch_config: the shipped configs.
    for name in ("default.toml", "kitti.toml"):
        put("launch_config", name, open(os.path.join(ROOT, "deploy", name), "rb").read())
    # mesh: a small real PLY (binary), an ASCII PLY and an OBJ tetrahedron.
    ply = open(os.path.join(REAL, "car-meshes", "modelnet-car-test", "car_0248.ply"), "rb").read()
    if len(ply) < MAX:
        put("mesh", "car.ply", b"\0" + ply)
    put("mesh", "tetra.ply", b"\0" + b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
        b"property float y\nproperty float z\nelement face 4\nproperty list uchar int vertex_indices\n"
        b"end_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 1 3\n3 0 2 3\n3 1 2 3\n")
    put("mesh", "tetra.obj", b"\1" + b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n"
        b"f 1 3 4\nf 2 3 4\n")


if __name__ == "__main__":
    main()
