#!/usr/bin/env python3
"""Measure SEP (background + extract + winpos) on the frames written by
`cargo run --release -p ag-imaging --example write_frames -- DIR N`, with the same figures as
`cargo run --release -p ag-imaging --example detection_trials -- N`: completeness per peak-SNR bin,
false positives per frame (2 px match radius), centroid rms per axis for isolated truth stars with
peak SNR > 20 and SEP flag 0, and time per frame (one core).

A measurement tool, not part of CI. Needs `pip install sep numpy` (SEP is LGPL; weave-ag does not
link it). Usage: python3 scripts/compare_sep.py DIR
"""
import glob
import os
import sys
import time

import numpy as np
import sep


def read_fits_u16(path):
    """Minimal reader for the frames the example writes (BITPIX 16, BZERO 32768)."""
    raw = open(path, "rb").read()
    pos, header = 0, {}
    while True:
        card = raw[pos:pos + 80].decode("ascii")
        pos += 80
        key = card[:8].strip()
        if key == "END":
            break
        if card[8:10] == "= ":
            header[key] = card[10:].split("/")[0].strip()
    pos = (pos + 2879) // 2880 * 2880
    nx, ny = int(header["NAXIS1"]), int(header["NAXIS2"])
    data = np.frombuffer(raw, dtype=">i2", count=nx * ny, offset=pos).astype(np.float32)
    return (data + float(header.get("BZERO", "0"))).reshape(ny, nx)


def associate(truth, det, radius=2.0):
    used = np.zeros(len(det), bool)
    out = [-1] * len(truth)
    order = np.argsort(-truth[:, 2])
    for i in order:
        if len(det) == 0:
            break
        d = np.hypot(det[:, 0] - truth[i, 0], det[:, 1] - truth[i, 1])
        d[used] = np.inf
        j = int(np.argmin(d))
        if d[j] < radius:
            used[j] = True
            out[i] = j
    return out


def main(directory):
    sep.set_extract_pixstack(1_000_000)
    for kind in ["sparse", "typical", "crowded", "lifu", "mos"]:
        files = sorted(f for f in glob.glob(os.path.join(directory, f"{kind}_*.fits")) if not f.endswith("_mask.fits"))
        found = total = fp = 0
        bins = np.zeros((5, 2))
        res, times = [], []
        for f in files:
            data = read_fits_u16(f)
            truth = np.loadtxt(f.replace(".fits", "_truth.csv"), delimiter=",", skiprows=1, ndmin=2)
            mask_path = f.replace(".fits", "_mask.fits")
            mask = read_fits_u16(mask_path) > 0 if os.path.exists(mask_path) else None
            t0 = time.perf_counter()
            bkg = sep.Background(data, mask=mask)
            sub = data - bkg
            objs = sep.extract(sub, 5.0, err=bkg.globalrms, mask=mask)
            x, y, wflag = sep.winpos(sub, objs["x"], objs["y"], 3.5 / 2.3548)
            times.append((time.perf_counter() - t0) * 1e3)
            det = np.column_stack([x, y]) if len(objs) else np.zeros((0, 2))
            a = associate(truth, det)
            matched = np.zeros(len(det), bool)
            for i, t in enumerate(truth):
                total += 1
                b = int(np.searchsorted([10, 20, 50, 100], t[3], side="right"))
                bins[b, 1] += 1
                j = a[i]
                if j >= 0:
                    found += 1
                    bins[b, 0] += 1
                    matched[j] = True
                    isolated = np.all((np.hypot(truth[:, 0] - t[0], truth[:, 1] - t[1]) > 8.0) | (np.arange(len(truth)) == i))
                    if t[3] > 20 and objs["flag"][j] == 0 and wflag[j] == 0 and isolated:
                        res.append((x[j] - t[0], y[j] - t[1]))
            fp += int((~matched).sum())
        res = np.array(res) if res else np.zeros((0, 2))
        rms = float(np.sqrt((res ** 2).sum() / (2 * max(len(res), 1))))
        comp = ", ".join(f"{b[0] / b[1]:.3f}" if b[1] else "-" for b in bins)
        print(f"SEP {sep.__version__} {kind}: completeness {found / max(total, 1):.3f} (SNR 5-10, 10-20, 20-50, 50-100, >100: {comp}); "
              f"false positives per frame {fp / max(len(files), 1):.2f}; centroid rms (SNR>20, per axis) {rms:.4f} px over {len(res)} stars; "
              f"time median {np.median(times):.2f} ms over {len(files)} frames")


if __name__ == "__main__":
    main(sys.argv[1])
