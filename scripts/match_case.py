#!/usr/bin/env python3
"""Write the typical `weave-ag match` case measured in BENCHMARKS.md: 300 reference stars in a
600 x 600 arcsec field (G 12-20) and 28 of them measured after a rotation of 0.3 deg, a shift of
(7, -4) arcsec and 0.1 arcsec of noise. Usage: scripts/match_case.py DIR (writes ref.csv and
meas.csv). Seeded: the same files every time. Standard library only."""
import math
import os
import random
import sys

out = sys.argv[1] if len(sys.argv) > 1 else "."
os.makedirs(out, exist_ok=True)
random.seed(3)
ref = [(i, random.uniform(-300, 300), random.uniform(-300, 300), random.uniform(12, 20)) for i in range(300)]
th, tx, ty = math.radians(0.3), 7.0, -4.0
sel = sorted(random.sample(ref, 28), key=lambda r: r[3])
with open(os.path.join(out, "ref.csv"), "w") as f:
    f.write("id,x,y,mag\n")
    for i, x, y, m in ref:
        f.write(f"r{i},{x:.4f},{y:.4f},{m:.2f}\n")
with open(os.path.join(out, "meas.csv"), "w") as f:
    f.write("id,x,y,mag\n")
    for k, (i, x, y, m) in enumerate(sel):
        X = math.cos(th) * x - math.sin(th) * y + tx + random.gauss(0, 0.1)
        Y = math.sin(th) * x + math.cos(th) * y + ty + random.gauss(0, 0.1)
        f.write(f"m{k},{X:.4f},{Y:.4f},{m + random.gauss(0, 0.1):.2f}\n")
