#!/usr/bin/env python3
"""Independent conformance checks of the Rust front-end (nfslam-vision) with OpenCV.

1. Descriptors: for the level-0 keypoints of the Rust output (position and angle taken as is),
   OpenCV's ORB computes descriptors with its own copy of the learned pattern and blur; the
   per-bit disagreement shows a wrong pattern entry (one bad test disagrees ~50% of the time).
2. Disparities: OpenCV SGBM on the pair gives a dense disparity map; the Rust stereo matches
   must agree with it (median absolute difference, fraction within 1 px).

3. Far-depth accuracy (`--bins`): the signed difference d - d_sgbm, binned by the SGBM
   disparity (1-3, 3-10, 10-30, over 30 px): median (bias) and 1.4826 MAD (spread) per bin,
   on the pair and, with `--sequence DIR --frames 0,25,50`, on frames of a KITTI sequence.
   SGBM is an independent matcher, not the truth: it has its own sub-pixel error (the rendered
   sequences' ground truth is `nfslam eval disparity`).

Usage: check_frontend.py [--pair DIR] [--features features.json] [--bins]
                         [--sequence DIR --frames 0,25,50]
Without --features it runs `cargo run --release -p nfslam-vision --example dump_features`.
"""
import argparse
import json
import os
import subprocess
import sys

import cv2
import numpy as np


def load_features(args, source=None, frame=None):
    if args.features and frame is None:
        with open(args.features) as f:
            return json.load(f)
    env = dict(os.environ)
    env.setdefault("CARGO_TARGET_DIR", "target/h-vision")
    cmd = ["cargo", "run", "--quiet", "--release", "-p", "nfslam-vision", "--example",
           "dump_features", "--", source or args.pair]
    if frame is not None:
        cmd += ["--frame", str(frame)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout)


BINS = [(1.0, 3.0), (3.0, 10.0), (10.0, 30.0), (30.0, float("inf"))]


def sgbm_disparity(left, right):
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=128, blockSize=5,
                                 P1=8 * 25, P2=32 * 25, uniquenessRatio=10,
                                 speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1,
                                 mode=cv2.STEREO_SGBM_MODE_HH)
    return sgbm.compute(left, right).astype(np.float32) / 16.0


def signed_differences(left, right, feats):
    """(d_sgbm, d - d_sgbm) of every matched keypoint with a valid SGBM value."""
    disp = sgbm_disparity(left, right)
    out = []
    for f in feats:
        if f["depth"] <= 0:
            continue
        x, y = int(round(f["x"])), int(round(f["y"]))
        ref = float(disp[y, x])
        if ref <= 0:
            continue
        out.append((ref, (f["x"] - f["u_right"]) - ref))
    return np.array(out).reshape(-1, 2)


def print_bins(name, samples):
    print(f"{name}: signed d - d_sgbm by SGBM disparity (matches within 1 px)")
    print("  bin px     matches  within1  median    1.4826 MAD  mean")
    for lo, hi in BINS:
        sel = samples[(samples[:, 0] >= lo) & (samples[:, 0] < hi)]
        e = sel[:, 1]
        inl = e[np.abs(e) <= 1.0]
        if len(inl) == 0:
            print(f"  {lo:>4.0}-{hi:<5.0} {len(sel):>7}        0")
            continue
        med = np.median(inl)
        mad = 1.4826 * np.median(np.abs(inl - med))
        print(f"  {lo:>4.0}-{hi:<5.0} {len(sel):>7} {len(inl):>8}  {med:+.3f}    {mad:.3f}      {inl.mean():+.3f}")


def check_descriptors(left, feats):
    kps0 = [f for f in feats if f["octave"] == 0]
    kps = [cv2.KeyPoint(float(f["x"]), float(f["y"]), 31.0, float(f["angle"]), float(f["response"]), 0)
           for f in kps0]
    orb = cv2.ORB_create(nfeatures=len(kps) + 10, scaleFactor=1.2, nlevels=1, edgeThreshold=19,
                         patchSize=31)
    kps_cv, desc_cv = orb.compute(left, kps)
    # OpenCV may drop keypoints near the border; match back by position.
    index = {(round(f["x"]), round(f["y"])): f for f in kps0}
    ours, theirs = [], []
    for k, d in zip(kps_cv, desc_cv):
        f = index.get((round(k.pt[0]), round(k.pt[1])))
        if f is None:
            continue
        ours.append(np.frombuffer(bytes.fromhex(f["descriptor"]), dtype=np.uint8))
        theirs.append(d)
    ours = np.unpackbits(np.array(ours), axis=1, bitorder="little")
    theirs = np.unpackbits(np.array(theirs), axis=1, bitorder="little")
    per_bit = (ours != theirs).mean(axis=0)
    per_kp = (ours != theirs).sum(axis=1)
    print(f"descriptors: {len(per_kp)} level-0 keypoints, mean Hamming to OpenCV {per_kp.mean():.2f}, "
          f"median {np.median(per_kp):.0f}, worst bit disagreement {per_bit.max():.3f} (bit {per_bit.argmax()})")
    return per_bit.max() < 0.2 and np.median(per_kp) <= 4


def check_disparities(left, right, feats):
    disp = sgbm_disparity(left, right)
    diffs = []
    for f in feats:
        if f["depth"] <= 0:
            continue
        x, y = int(round(f["x"])), int(round(f["y"]))
        ref = disp[y, x]
        if ref <= 0:
            continue
        diffs.append(abs((f["x"] - f["u_right"]) - ref))
    diffs = np.array(diffs)
    within1 = (diffs < 1.0).mean()
    print(f"disparities: {len(diffs)} matches with an SGBM value, median |d - d_sgbm| "
          f"{np.median(diffs):.3f} px, within 1 px {within1:.3f}, within 3 px {(diffs < 3).mean():.3f}")
    return np.median(diffs) < 0.5 and (diffs < 3).mean() > 0.9


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pair", default="../shared/realdata/kitti-stereo-pair")
    ap.add_argument("--features")
    ap.add_argument("--bins", action="store_true", help="binned signed differences to SGBM")
    ap.add_argument("--sequence", help="KITTI-layout sequence for the binned comparison")
    ap.add_argument("--frames", default="0", help="frames of --sequence, comma-separated")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    if args.sequence:
        all_samples = []
        for i in [int(x) for x in args.frames.split(",")]:
            name = f"{i:06d}.png"
            left = cv2.imread(os.path.join(args.sequence, "image_0", name), cv2.IMREAD_GRAYSCALE)
            right = cv2.imread(os.path.join(args.sequence, "image_1", name), cv2.IMREAD_GRAYSCALE)
            if left is None or right is None:
                sys.exit(f"{args.sequence}: cannot read frame {i}")
            feats = load_features(args, args.sequence, i)["features"]
            all_samples.append(signed_differences(left, right, feats))
        print_bins(f"{args.sequence} frames {args.frames}", np.concatenate(all_samples))
        return
    left = cv2.imread(os.path.join(args.pair, "left.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(os.path.join(args.pair, "right.png"), cv2.IMREAD_GRAYSCALE)
    if left is None or right is None:
        sys.exit(f"{args.pair}: cannot read left.png/right.png")
    data = load_features(args)
    feats = data["features"]
    print("stats:", data["stats"])
    ok = check_descriptors(left, feats)
    ok = check_disparities(left, right, feats) and ok
    if args.bins:
        print_bins(args.pair, signed_differences(left, right, feats))
    print("OK" if ok else "FAILED")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
