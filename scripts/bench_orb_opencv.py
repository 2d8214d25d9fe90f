#!/usr/bin/env python3
"""Times OpenCV's ORB (one thread) on an image, for `nfslam bench frontend`.

Prints one JSON object: {"median_ms", "median_cpu_ms" (thread CPU time), "n_keypoints",
"opencv_version", "samples_ms", "samples_cpu_ms"} (the samples let the caller pool them with
runs interleaved with its own). Same settings as the
Rust extractor's KITTI defaults: nfeatures, scale 1.2, 8 levels, FAST threshold 20.
"""
import argparse
import json
import statistics
import time

import cv2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--image", required=True)
    ap.add_argument("--features", type=int, default=2000)
    ap.add_argument("--iterations", type=int, default=30)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    img = cv2.imread(args.image, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"{args.image}: cannot read image")
    orb = cv2.ORB_create(nfeatures=args.features, scaleFactor=1.2, nlevels=8, fastThreshold=20)
    orb.detectAndCompute(img, None)  # warm-up
    times = []
    cpu = []
    n = 0
    for _ in range(max(1, args.iterations)):
        t = time.perf_counter()
        c = time.thread_time()
        kps, _desc = orb.detectAndCompute(img, None)
        cpu.append((time.thread_time() - c) * 1e3)
        times.append((time.perf_counter() - t) * 1e3)
        n = len(kps)
    print(json.dumps({"median_ms": statistics.median(times), "median_cpu_ms": statistics.median(cpu),
                      "n_keypoints": n, "opencv_version": cv2.__version__,
                      "samples_ms": times, "samples_cpu_ms": cpu}))


if __name__ == "__main__":
    main()
