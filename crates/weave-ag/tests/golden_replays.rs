//! Regression: replay lines recorded on the main branch before the engine redesign (issue 14),
//! re-recorded once when the simulator became the calibrated twin of issue 17 (a new star-count
//! model gives every field other stars; acquisition offsets and rotator moves take time; the
//! baseline MOS AG has no spiral search, the operator acquires with the FPI instead), and for
//! the MOS lines and two LIFU ones when each MOS fibre got its own share of the image motion and
//! the improved LIFU acquisition its drift lead and longer cloud exposures (`lifug17` now leads
//! a drift of 35 arcsec/h; `cloudfail` acquired at transparency 0.003 in 120-s exposures, so it
//! is now at 0.0003, where it still fails, after its 600 s wait), and every line when the
//! twin's telescope got its offset errors (`twin::OFFSET_ERROR`) and the improved LIFU AG its
//! 5-s first exposures in rich fields, its hand-over on a move its frame trusts (one frame
//! fewer) and its 900 s cloud wait (`cloudfail` still fails, after it), and every line again
//! when the twin's telescope got its slow pointing jitter (`twin::TRACKING_JITTER`) and the
//! baseline LIFU AG the paper's placement limits (0.3 arcsec, 0.01 deg), and every line but
//! `cloudfail` and `moscloud` once more when the sky got its background galaxies and asteroids
//! and the MOS fibres the relay's blur (the LIFU frames have other sources, every MOS fibre a
//! wider PSF; no line's frame count changed), and the ten improved LIFU lines when that AG took
//! its acquisition PA where the telescope points, filtered it across frames and started
//! guiding's rotation filter from it, with the guide stars' shared error kept apart (the
//! baseline and MOS lines unchanged; no frame count changed), and every line when the twin's
//! seeing began to wander through each OB and the split of the guiding residual between the
//! telescope's jitter and each star's image motion was calibrated to both modes of Table 2 at
//! once (`twin::TRACKING_JITTER`, `IMAGE_MOTION_1S_ARCSEC`, `MOS_COMMON_TILT_FRACTION`), the
//! LIFU guider began to follow the seeing and the detector to keep stars narrower than 2 px
//! (other frames everywhere; `mosb4` converged 9 frames sooner, `moswtl5` 5, three others by 1 or 2,
//! `cloud0.03` one later), and the ten improved LIFU lines when a star whose scatter about the
//! rotation fits stands out against the others' began to weigh less in them (no frame count
//! changed), and `lifubp13` and `lifug17` when a guide star asked for by its magnitude began to
//! be isolated as the AG's own choice is (another guide star; no frame count changed), must
//! reproduce their telemetry
//! bit for bit. `tests/data/golden_replays.tsv` holds, per line,
//! a name, the FNV-1a-64 digest of `telemetry.csv` as that main wrote it, its line count and the
//! replay line. The set covers LIFU (plain, paper baseline, blended, dithers, ephemeris,
//! rotator-encoder fault, cloud, a failed acquisition) and MOS (plain, baseline, blended,
//! WEAVE-Tumble-Less, few fibres, rotation, cloud with a spiral search).
//!
//! A digest that changes means the AG now does something else on the same frames: either a
//! bug, or a deliberate change whose telemetry difference must be explained and the file
//! re-recorded in the same commit.

mod common;

fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[test]
fn fnv_matches_published_vectors() {
    // Test vectors from the FNV reference (Fowler, Noll, Vo; draft-eastlake-fnv).
    assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
    assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
}

/// Replay one recorded line; a description of the difference, if any.
fn check(dir: &std::path::Path, line: &str) -> Option<String> {
    let mut parts = line.splitn(4, '\t');
    let (name, digest, count, replay) =
        (parts.next().unwrap(), parts.next().unwrap(), parts.next().unwrap(), parts.next().unwrap());
    let out = dir.join(name);
    let o = common::run(&["simulate", "--replay", replay, "--survey", "none", "--out", out.to_str().unwrap()]);
    if !o.status.success() {
        return Some(format!("{name}: {}", String::from_utf8_lossy(&o.stderr)));
    }
    let csv = std::fs::read(out.join("telemetry.csv")).unwrap();
    let got = format!("{:016x}", fnv1a64(&csv));
    let lines = csv.iter().filter(|&&b| b == b'\n').count();
    (got != digest || lines.to_string() != count)
        .then(|| format!("{name}: digest {got} (recorded {digest}), {lines} lines (recorded {count})"))
}

#[test]
fn recorded_replays_reproduce_their_telemetry_bit_for_bit() {
    let table = include_str!("data/golden_replays.tsv");
    let dir = common::tmpdir("golden");
    let lines: Vec<&str> = table.lines().filter(|l| !l.trim().is_empty()).collect();
    let n = lines.len();
    // Two at a time (the machine's two cores); each replay is its own process.
    let failures: Vec<String> = std::thread::scope(|scope| {
        let handles: Vec<_> = lines
            .chunks(lines.len().div_ceil(2))
            .map(|chunk| {
                let dir = &dir;
                scope.spawn(move || chunk.iter().filter_map(|line| check(dir, line)).collect::<Vec<String>>())
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(n, 20, "the table holds 20 recorded replays");
    assert!(failures.is_empty(), "telemetry differs from the recording:\n{}", failures.join("\n"));
    let _ = std::fs::remove_dir_all(&dir);
}
