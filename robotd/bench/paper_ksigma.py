#!/usr/bin/env python3
"""The ARES paper's method as a plain script, the way one would write it from the paper: a reference for the
whole-process wall-time comparison in `robotd bench` (robotd replay must take ≤ 0.3× this script's time).

Per frame: Shi-Tomasi in a central region of interest, Lucas–Kanade to the next frame, the μ ± kσ filter
(k = 1) on each displacement component, the mean of the rest, summed; pixels to metres at the image centre.
Usage: paper_ksigma.py REC
"""

import sys

import cv2
import numpy as np
import yaml

rec = sys.argv[1]
with open(f"{rec}/recording.yaml") as f:
    meta = yaml.safe_load(f)
frames = np.load(f"{rec}/frames.npy", mmap_mode="r")
cam = meta["camera"]
h, w = frames.shape[1:]
mask = np.zeros((h, w), np.uint8)
mask[h // 4 : h - h // 4, w // 4 : w - w // 4] = 255
total = np.zeros(2)
prev = np.array(frames[0])
for i in range(1, len(frames)):
    cur = np.array(frames[i])
    pts = cv2.goodFeaturesToTrack(prev, 100, 0.01, 5, mask=mask)
    if pts is not None:
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None)
        d = (nxt - pts).reshape(-1, 2)[st.ravel() == 1]
        if len(d):
            for k in range(2):
                x = d[:, k]
                kept = x[np.abs(x - x.mean()) <= x.std()]
                total[k] += kept.mean() if len(kept) else 0.0
    prev = cur
metres_per_px = cam["mount"]["height_m"] / cam["intrinsics"]["fx"]
# Floor moving down the image means driving forward; moving right means driving left.
print(f"forward {total[1] * metres_per_px:.4f} m, left {total[0] * metres_per_px:.4f} m")
