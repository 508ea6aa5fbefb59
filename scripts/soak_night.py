#!/usr/bin/env python3
"""Write a ten-hour night for the sequencer with faults in every OB (examples/SOAK_NIGHT.toml):
60 OBs of 600 s, LIFU and MOS in turn, from 2026-03-10T19:00Z, each on a field near the
meridian when it starts, each with two faults (seeded: kinds and times drawn, durations 5-90 s,
so each is one the AG should ride through). Used by the soak in BENCHMARKS.md ("Reliability"):

  weave-ag serve --speed max --start 2026-03-10T19:00:00Z --out DIR &
  weave-ag sequencer --server URL --queue examples/SOAK_NIGHT.toml --report steps.json
"""
import random

KINDS = ["camera_timeout", "camera_restart", "blank_frame", "corrupt_frame", "tcs_refuses",
         "tcs_drop", "cloud", "trail", "saturated", "rotator_glitch"]
rng = random.Random(18)
lines = ["# A ten-hour night with faults in every OB: written by scripts/soak_night.py (see it).",
         "[night]", 'name = "soak night 2026-03-10, faults in every OB"',
         "settle = { arcsec = 0.5, time_s = 10, timeout_s = 300 }", ""]
# La Palma's local sidereal time at 2026-03-10T19:00Z is about 5.0 h; an OB takes about 12 min.
lst0_deg = 76.0
for k in range(60):
    mos = k % 2 == 1
    ra = (lst0_deg + k * 12 / 60 * 15.04 + rng.uniform(-5, 5)) % 360
    dec = rng.uniform(20, 45)
    faults = []
    for _ in range(2):
        kind = rng.choice(KINDS)
        at = rng.randint(200, 700)
        dur = 8 if kind == "trail" else rng.randint(5, 90)
        faults.append(f"{kind}@{at}+{dur}")
    lines += ["[[step]]", 'kind = "ob"', "[step.ob]", f'mode = "{"mos" if mos else "lifu"}"', f"ob_id = {201 + k}",
              f"field = {{ ra_deg = {ra:.2f}, dec_deg = {dec:.2f}, sky_pa_deg = {rng.uniform(0, 90):.1f} }}"]
    if mos:
        lines += ['fibres = "auto"', "seeing_arcsec = 0.8"]
    lines += ["exposures = 1", "exposure_s = 600", "readout_s = 0", f'faults = "{",".join(faults)}"', ""]
open("examples/SOAK_NIGHT.toml", "w").write("\n".join(lines))
