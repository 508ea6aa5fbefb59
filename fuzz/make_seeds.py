#!/usr/bin/env python3
"""Write the seed inputs of the fuzz corpus (fuzz/corpus/TARGET/seed-*): small valid examples
of each format, from which libFuzzer's runs grew the rest. Run from the repository root."""
import json, os, struct

root = "fuzz/corpus"

def put(target, name, data):
    d = os.path.join(root, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "seed-" + name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())

def card(k, v):
    if isinstance(v, bool):
        v = "T" if v else "F"
        s = f"{k:<8}= {v:>20}"
    elif isinstance(v, str):
        s = f"{k:<8}= '{v:<8}'"
    else:
        s = f"{k:<8}= {v:>20}"
    return s.ljust(80)

def header(cards):
    text = "".join(card(k, v) for k, v in cards) + "END".ljust(80)
    text += " " * (-len(text) % 2880)
    return text.encode()

def pad(b):
    return b + b"\0" * (-len(b) % 2880)

# FITS: 16-bit with BZERO, 32-bit float, and a primary header with a binary table.
img16 = header([("SIMPLE", True), ("BITPIX", 16), ("NAXIS", 2), ("NAXIS1", 4), ("NAXIS2", 3),
                ("BZERO", 32768), ("BSCALE", 1), ("EXPTIME", 5.0)])
put("fits", "int16", img16 + pad(struct.pack(">12h", *range(-6, 6))))
imgf = header([("SIMPLE", True), ("BITPIX", -32), ("NAXIS", 2), ("NAXIS1", 3), ("NAXIS2", 2)])
put("fits", "float32", imgf + pad(struct.pack(">6f", 1.5, 2.5, float("nan"), 4.0, -1.0, 1e30)))
prim = header([("SIMPLE", True), ("BITPIX", 8), ("NAXIS", 0), ("EXTEND", True)])
tab = header([("XTENSION", "BINTABLE"), ("BITPIX", 8), ("NAXIS", 2), ("NAXIS1", 12), ("NAXIS2", 2),
              ("PCOUNT", 0), ("GCOUNT", 1), ("TFIELDS", 2), ("TTYPE1", "FRAME"), ("TFORM1", "1J"),
              ("TTYPE2", "DX"), ("TFORM2", "1D"), ("EXTNAME", "AGTELEM")])
put("fits", "table", prim + tab + pad(struct.pack(">idid", 1, 0.25, 2, -0.5)))

# Gaia CSV, as the archive writes it (the repository's own test cone).
with open("crates/ag-catalog/tests/data/gaia_cone_280_35.csv") as f:
    put("gaia_csv", "cone", f.read())
put("gaia_csv", "empty_fields", "source_id,ra,dec,pmra,pmdec,parallax,radial_velocity,phot_g_mean_mag,ref_epoch\n"
    "1,165.0,35.0,,,,,12.5,2016.0\n2,165.01,35.02,-3.1,4.2,1.5,,15.0,2016.0\n")

# Telemetry CSV: the header and three rows of a simulated OB.
with open("out/simulate/telemetry.csv") as f:
    lines = f.read().splitlines()
put("telemetry_csv", "ob", "\n".join(lines[:4]) + "\n")
put("telemetry_csv", "cut_short", "\n".join(lines[:3]) + "\n" + lines[3][:40])

# FIBRES.csv.
cols = "fibre_id,deployed,plate_x_mm,plate_y_mm,plate_rot_deg,source_id,ra,dec,pmra,pmdec,parallax,radial_velocity,phot_g_mean_mag,ref_epoch"
put("fibres_csv", "two", cols + "\n1,1,-120.5,80.25,0,111,165.1,35.2,1.0,-2.0,0.5,,14.2,2016.0\n"
    "2,0,0,0,0,222,165.0,35.0,,,,,15.0,2016.0\n3,1,60,-90,0,333,164.9,34.8,,,,,13.1,\n")

# TCS line protocol: one line per command.
tcs = [{"cmd": "time"}, {"cmd": "slew", "ra": 165, "dec": 35, "pa": 40}, {"cmd": "offset", "dx": 5, "dy": -3},
       {"cmd": "rotator_offset", "d": 0.01}, {"cmd": "set_guiding", "on": True},
       {"cmd": "guide", "dx": 0.2, "dy": -0.1, "drot": 0.0001}, {"cmd": "state"}, {"cmd": "weather"},
       {"cmd": "sleep", "s": 5}, {"cmd": "set_focus", "mm": 0.05}, {"cmd": "set_offset_rate", "rx": 0.01, "ry": 0},
       {"cmd": "move_field", "ra": 165.01, "dec": 35, "pa": 40}, {"cmd": "eop"}, {"cmd": "site"}]
put("tcs_line", "session", "".join(json.dumps(c) + "\n" for c in tcs))

# Guide packets: STX 'G' dx dy (mas, i32 LE) drot (udeg) XOR ETX; a good one, a bad checksum,
# noise then a good one.
def packet(dx, dy, drot, bad=False):
    body = b"G" + struct.pack("<iii", dx, dy, drot)
    x = 0
    for b in body:
        x ^= b
    return b"\x02" + body + bytes([x ^ (1 if bad else 0)]) + b"\x03"
put("guide_packets", "good", packet(250, -120, 15))
put("guide_packets", "mixed", packet(1, 2, 3, bad=True) + b"\x00\x02junk" + packet(-2000, 40000, -5))

# API JSON bodies.
put("api_json", "lifu", json.dumps({"mode": "lifu", "ob_id": 11, "field": {"ra_deg": 165, "dec_deg": 35, "sky_pa_deg": 40},
    "exposures": 2, "exposure_s": 900, "readout_s": 30, "dithers": [[0, 0], [2.5, -1]],
    "settle": {"arcsec": 0.3, "time_s": 10, "timeout_s": 120}}))
put("api_json", "mos", json.dumps({"mode": "mos", "ob_id": 12, "field": {"ra_deg": 165, "dec_deg": 35}, "fibres": [
    {"fibre_id": 1, "plate_x_mm": -120.5, "plate_y_mm": 80.25, "source_id": 111, "ra": 165.1, "dec": 35.2,
     "phot_g_mean_mag": 14.2}], "seeing_arcsec": 0.8, "exposures": 1, "exposure_s": 600}))
put("api_json", "ephemeris", json.dumps({"mode": "lifu", "ob_id": 13, "field": {"ra_deg": 10, "dec_deg": 5},
    "exposures": 1, "exposure_s": 300, "ephemeris": {"rate_arcsec_s": [0.01, -0.02]}}))
put("api_json", "focus", json.dumps({"mode": "mos", "steps": 9, "step_mm": 0.05, "seeing_arcsec": 0.9}))
put("api_json", "calibrate", json.dumps({"kind": "positions"}))

# PHD2 lines.
phd2 = ['{"method":"guide","params":{"settle":{"pixels":1.5,"time":10,"timeout":60},"recalibrate":false},"id":1}',
        '{"method":"dither","params":[10,false,{"pixels":1.5,"time":8,"timeout":30}],"id":2}',
        '[{"method":"get_app_state","id":3},{"method":"get_pixel_scale"}]',
        '{"method":"set_lock_position","params":[100.5,200.25,true],"id":"x"}']
put("phd2_line", "session", "".join(l + "\r\n" for l in phd2))
