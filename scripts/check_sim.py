#!/usr/bin/env python3
"""Independent check of an `nfslam sim` output directory (KITTI odometry layout).

Parses every file with its own code (a minimal PNG decoder on zlib, numpy for the binary
files) and compares with `summary.json`, which the Rust side wrote from its in-memory data:

  calib.txt      P0..P3 and Tr; intrinsics and baseline equal the summary's camera
  times.txt      one stamp per frame, 10 Hz
  poses.txt      one 3x4 per frame, orthonormal rotations, frame 0 = identity, last position
  instance_0/    16-bit KITTI-MOTS PNGs: ids, pixel counts and mask boxes per frame
  boxes_2d.txt   the same boxes as text
  labels.txt     KITTI tracking labels: field count, ids visible in that frame, boxes in image,
                 3D boxes that contain the car's GT mesh (objects/ PLY + cars.json pose)
  velodyne/      float32 x y z i; point counts; road points at -1.73 m; lidar hits in car boxes
  image_0/       8-bit grey PNGs: mean grey value per frame

Usage: check_sim.py DIR [--frames K]   (K: frames whose PNGs are decoded, default 8; the
text and binary files are checked for every frame)
Prints one line per check and ends with 'N passed, M failed'; exit status 1 on failure.
"""

import argparse
import json
import math
import os
import struct
import sys
import zlib

import numpy as np

RESULTS = []


def check(name, ok, detail=""):
    RESULTS.append((name, bool(ok)))
    print(("PASS " if ok else "FAIL ") + name + (": " + detail if detail else ""))


def read_png(path):
    """Decode a non-interlaced greyscale PNG (8 or 16 bit) into a numpy array."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG")
    pos = 8
    idat = b""
    width = height = depth = ctype = None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if ctype != 0 or interlace != 0:
                raise ValueError(f"{path}: not a plain grey PNG (type {ctype})")
        elif kind == b"IDAT":
            idat += body
        elif kind == b"IEND":
            break
    raw = zlib.decompress(idat)
    bpp = depth // 8
    stride = width * bpp
    out = np.zeros((height, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.int32)
    p = 0
    for y in range(height):
        ftype = raw[p]
        line = np.frombuffer(raw, dtype=np.uint8, count=stride, offset=p + 1).astype(np.int32)
        p += 1 + stride
        cur = np.zeros(stride, dtype=np.int32)
        if ftype == 0:
            cur = line
        elif ftype == 2:
            cur = (line + prev) & 255
        else:
            for x in range(stride):
                a = cur[x - bpp] if x >= bpp else 0
                b = prev[x]
                c = prev[x - bpp] if x >= bpp else 0
                if ftype == 1:
                    pred = a
                elif ftype == 3:
                    pred = (a + b) // 2
                elif ftype == 4:
                    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                    pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                else:
                    raise ValueError(f"{path}: bad filter {ftype}")
                cur[x] = (line[x] + pred) & 255
        out[y] = cur
        prev = cur
    if depth == 16:
        return (out[:, 0::2].astype(np.uint16) << 8) | out[:, 1::2].astype(np.uint16)
    return out


def read_ply_vertices(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: not binary little endian")
    nv = 0
    props = 0
    in_vertex = False
    for line in header:
        t = line.split()
        if t[:2] == ["element", "vertex"]:
            nv = int(t[2])
            in_vertex = True
        elif t and t[0] == "element":
            in_vertex = False
        elif t and t[0] == "property" and in_vertex:
            if t[1] != "double":
                raise ValueError(f"{path}: expected double vertex properties")
            props += 1
    v = np.frombuffer(data, dtype="<f8", count=nv * props, offset=end).reshape(nv, props)
    return v[:, :3]


def read_matrix_lines(path, n):
    rows = []
    with open(path) as f:
        for i, line in enumerate(f):
            if line.strip():
                vals = [float(x) for x in line.split()]
                if len(vals) != n:
                    raise ValueError(f"{path}:{i + 1}: {len(vals)} values, expected {n}")
                rows.append(vals)
    return np.array(rows)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--frames", type=int, default=8, help="frames whose PNGs are decoded (slow in pure Python)")
    a = ap.parse_args()
    d = a.dir
    s = json.load(open(os.path.join(d, "summary.json")))
    n = s["frames"]
    k = min(n, a.frames)
    W, H = s["width"], s["height"]

    # calib.txt
    calib = {}
    for line in open(os.path.join(d, "calib.txt")):
        key, vals = line.split(":", 1)
        calib[key.strip()] = np.array([float(x) for x in vals.split()]).reshape(3, 4)
    P0, P1 = calib["P0"], calib["P1"]
    fx, fy, cx, cy, b = s["camera"]
    cam_ok = (
        abs(P0[0, 0] - fx) < 1e-9
        and abs(P0[1, 1] - fy) < 1e-9
        and abs(P0[0, 2] - cx) < 1e-9
        and abs(P0[1, 2] - cy) < 1e-9
        and abs(-P1[0, 3] / P1[0, 0] - b) < 1e-12
    )
    check("calib intrinsics and baseline", cam_ok, f"fx {P0[0, 0]} baseline {-P1[0, 3] / P1[0, 0]}")
    Tr = np.vstack([calib["Tr"], [0, 0, 0, 1]])
    check("calib Tr is rigid", np.allclose(Tr[:3, :3] @ Tr[:3, :3].T, np.eye(3), atol=1e-9))

    # times.txt, poses.txt
    t = read_matrix_lines(os.path.join(d, "times.txt"), 1)[:, 0]
    check("times count and 10 Hz", len(t) == n and np.allclose(np.diff(t), 0.1), f"{len(t)} stamps")
    poses = read_matrix_lines(os.path.join(d, "poses.txt"), 12).reshape(-1, 3, 4)
    rot_err = max(np.abs(p[:, :3] @ p[:, :3].T - np.eye(3)).max() for p in poses)
    check("poses count", len(poses) == n, f"{len(poses)}")
    check("poses rotations orthonormal", rot_err < 1e-9, f"max error {rot_err:.2e}")
    check("frame 0 is the world origin", np.allclose(poses[0], np.hstack([np.eye(3), np.zeros((3, 1))]), atol=1e-12))
    check("last position", np.allclose(poses[-1][:, 3], s["last_position"], atol=1e-9))

    # Cars and their meshes.
    cars = {c["id"]: c for c in json.load(open(os.path.join(d, "objects", "cars.json")))}
    check("objects/cars.json count", len(cars) == s["cars"], f"{len(cars)} cars")
    meshes = {}
    worst = 0.0
    for cid, c in cars.items():
        v = read_ply_vertices(os.path.join(d, "objects", f"car_{cid:03d}.ply"))
        meshes[cid] = v
        he = np.array(c["half_extents"])
        worst = max(worst, (np.abs(v) - he).max())
    check("GT meshes inside their tight boxes", worst < 1e-6, f"max excess {worst:.2e} m")

    # MOTS PNGs and boxes_2d.txt against the summary.
    boxes = {}
    for line in open(os.path.join(d, "boxes_2d.txt")):
        f, i, x1, y1, x2, y2, px = (int(x) for x in line.split())
        boxes[(f, i)] = (x1, y1, x2, y2, px)
    mots_ok = True
    detail = ""
    for f in range(k):
        m = read_png(os.path.join(d, "instance_0", f"{f:06d}.png"))
        if m.shape != (H, W):
            mots_ok, detail = False, f"frame {f} shape {m.shape}"
            break
        ids = sorted(int(v) for v in np.unique(m) if v != 0)
        want = s["objects"][f]
        if ids != [1000 + o["id"] for o in want]:
            mots_ok, detail = False, f"frame {f}: ids {ids}"
            break
        for o in want:
            ys, xs = np.nonzero(m == 1000 + o["id"])
            box = [int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())]
            if box != o["mask_box"] or len(xs) != o["pixels"] or boxes[(f, o["id"])] != (*box, len(xs)):
                mots_ok, detail = False, f"frame {f} car {o['id']}: {box} {len(xs)} vs {o}"
                break
        if not mots_ok:
            break
    check(f"MOTS instance PNGs and boxes_2d.txt ({k} frames)", mots_ok, detail)

    # Images.
    img_ok = True
    for f in range(k):
        im = read_png(os.path.join(d, "image_0", f"{f:06d}.png"))
        if im.shape != (H, W) or abs(im.mean() - s["mean_left"][f]) > 1e-9:
            img_ok = False
            detail = f"frame {f}: mean {im.mean()} vs {s['mean_left'][f]}"
            break
    check(f"left images decode with the Rust means ({k} frames)", img_ok, "" if img_ok else detail)

    # Labels.
    labels = []
    for i, line in enumerate(open(os.path.join(d, "labels.txt"))):
        tok = line.split()
        if len(tok) != 17:
            check("labels field count", False, f"line {i + 1}: {len(tok)} fields")
            break
        labels.append(tok)
    check("labels count", len(labels) == s["labels"], f"{len(labels)}")
    lab_ok = True
    box_worst = 0.0
    detail = ""
    for tok in labels:
        f, tid = int(tok[0]), int(tok[1])
        vis = {o["id"] for o in s["objects"][f]}
        x1, y1, x2, y2 = map(float, tok[6:10])
        h, w, l = map(float, tok[10:13])
        loc = np.array(list(map(float, tok[13:16])))
        ry = float(tok[16])
        if tid not in vis or not (0 <= x1 <= x2 <= W - 1 and 0 <= y1 <= y2 <= H - 1):
            lab_ok, detail = False, f"frame {f} track {tid}"
            break
        # Mesh in the camera: world -> camera with poses.txt, object -> world from cars.json.
        c = cars[tid]
        Two = np.vstack([np.array(c["t_world_object"]).reshape(3, 4), [0, 0, 0, 1]])
        Twc = np.vstack([poses[f], [0, 0, 0, 1]])
        Tco = np.linalg.inv(Twc) @ Two
        v = meshes[tid]
        pc = (Tco[:3, :3] @ v.T).T + Tco[:3, 3]
        centre = loc - np.array([0, h / 2, 0])
        R = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
        q = (R.T @ (pc - centre).T).T
        excess = (np.abs(q) - np.array([l / 2, h / 2, w / 2])).max()
        box_worst = max(box_worst, excess)
    check("labels name cars visible in their frame, 2D boxes in the image", lab_ok, detail)
    check("label 3D boxes contain the GT meshes", box_worst < 1e-6, f"max excess {box_worst:.2e} m")

    # Velodyne.
    if s["lidar_points"]:
        velo_ok = True
        road_frac = []
        in_box = 0
        for f in range(n):
            pts = np.fromfile(os.path.join(d, "velodyne", f"{f:06d}.bin"), dtype="<f4").reshape(-1, 4)
            if len(pts) != s["lidar_points"][f]:
                velo_ok = False
                break
            ahead = pts[(pts[:, 0] > 3) & (pts[:, 0] < 12) & (np.abs(pts[:, 1]) < 1.5)]
            if len(ahead):
                road_frac.append(np.mean(np.abs(ahead[:, 2] + 1.73) < 5e-3))
            # Lidar points inside labelled car boxes of this frame.
            pc = (Tr[:3, :3] @ pts[:, :3].T.astype(np.float64)).T + Tr[:3, 3]
            for tok in labels:
                if int(tok[0]) != f:
                    continue
                h, w, l = map(float, tok[10:13])
                loc = np.array(list(map(float, tok[13:16])))
                ry = float(tok[16])
                R = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
                q = (R.T @ (pc - (loc - np.array([0, h / 2, 0]))).T).T
                inside = np.all(np.abs(q) <= np.array([l / 2, h / 2, w / 2]) + 0.01, axis=1)
                in_box += int(inside.sum())
        check("velodyne point counts", velo_ok)
        rf = float(np.mean(road_frac)) if road_frac else 0.0
        check("road ahead at -1.73 m in the velodyne frame", rf > 0.9, f"{rf:.3f} of points")
        check("lidar hits inside labelled car boxes", in_box > 100 * n, f"{in_box} points")

    passed = sum(ok for _, ok in RESULTS)
    failed = len(RESULTS) - passed
    print(f"{passed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
