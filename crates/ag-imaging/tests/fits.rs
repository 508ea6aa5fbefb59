//! FITS reading and writing: round trips for every BITPIX, tables, and corrupt input that must
//! give a named error, never a panic (a property test feeds random and mutated bytes).

use ag_imaging::fits::*;
use proptest::prelude::*;

fn sample_image() -> Image {
    let (nx, ny) = (37, 23);
    let data: Vec<f32> = (0..nx * ny).map(|i| (i as f32 * 7.3) % 60000.0).collect();
    let mut header = Header::new();
    header.set("DATE-OBS", Value::Str("2025-07-07T23:30:00.000".into()), "start of exposure");
    header.set("EXPTIME", Value::Float(10.5), "s");
    header.set("AGMODE", Value::Str("LIFU".into()), "");
    header.set("NGUIDE", Value::Int(3), "");
    header.set("FLIPPED", Value::Logical(false), "");
    header.add_text("COMMENT", "written by the test");
    Image { nx, ny, data, header }
}

#[test]
fn float_and_unsigned_round_trips_keep_pixels_and_keywords() {
    let img = sample_image();
    for storage in [Storage::Float32, Storage::Unsigned16] {
        let bytes = write_fits(&img, storage, &[]);
        assert_eq!(bytes.len() % 2880, 0);
        let back = read_image(&bytes).unwrap();
        assert_eq!((back.nx, back.ny), (img.nx, img.ny));
        for (a, b) in img.data.iter().zip(&back.data) {
            let expect = if storage == Storage::Unsigned16 { a.round() } else { *a };
            assert_eq!(expect, *b);
        }
        assert_eq!(back.header.get_str("DATE-OBS"), Some("2025-07-07T23:30:00.000"));
        assert_eq!(back.header.get_f64("EXPTIME"), Some(10.5));
        assert_eq!(back.header.get("NGUIDE"), Some(&Value::Int(3)));
        assert_eq!(back.header.get("FLIPPED"), Some(&Value::Logical(false)));
    }
}

/// Build a FITS file by hand for BITPIX values the writer does not produce.
fn handmade(bitpix: i64, bzero: f64, bscale: f64, pixels: &[u8], nx: usize, ny: usize) -> Vec<u8> {
    let mut cards = [
        "SIMPLE  =                    T".to_string(),
        format!("BITPIX  = {bitpix:>20}"),
        "NAXIS   =                    2".to_string(),
        format!("NAXIS1  = {nx:>20}"),
        format!("NAXIS2  = {ny:>20}"),
        format!("BZERO   = {bzero:>20.1}"),
        format!("BSCALE  = {bscale:>20.1}"),
        "END".to_string(),
    ];
    let mut out = Vec::new();
    for c in cards.iter_mut() {
        while c.len() < 80 {
            c.push(' ');
        }
        out.extend_from_slice(c.as_bytes());
    }
    while out.len() % 2880 != 0 {
        out.push(b' ');
    }
    out.extend_from_slice(pixels);
    while out.len() % 2880 != 0 {
        out.push(0);
    }
    out
}

#[test]
fn every_bitpix_with_bzero_and_bscale() {
    let vals: [i32; 4] = [-3, 0, 7, 1000];
    let b16: Vec<u8> = vals.iter().flat_map(|v| (*v as i16).to_be_bytes()).collect();
    let b32: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
    let bf32: Vec<u8> = vals.iter().flat_map(|v| (*v as f32).to_be_bytes()).collect();
    let bf64: Vec<u8> = vals.iter().flat_map(|v| (*v as f64).to_be_bytes()).collect();
    for (bitpix, bytes) in [(16, b16), (32, b32), (-32, bf32), (-64, bf64)] {
        let img = read_image(&handmade(bitpix, 100.0, 2.0, &bytes, 2, 2)).unwrap();
        let expect: Vec<f32> = vals.iter().map(|v| (*v as f32) * 2.0 + 100.0).collect();
        assert_eq!(img.data, expect, "BITPIX {bitpix}");
    }
    let img = read_image(&handmade(8, 0.0, 1.0, &[1, 2, 250, 255], 2, 2)).unwrap();
    assert_eq!(img.data, vec![1.0, 2.0, 250.0, 255.0]);
}

#[test]
fn binary_tables_round_trip() {
    let t = Table {
        name: "AGTELEM".into(),
        columns: vec![
            (
                "time_utc".into(),
                Column::Str(vec!["2025-07-07T23:30:00.000".into(), "2025-07-07T23:30:10.000".into()], 24),
            ),
            ("dx_arcsec".into(), Column::F64(vec![0.125, -0.25])),
            ("n_stars".into(), Column::I32(vec![3, 4])),
            ("frame".into(), Column::I64(vec![1, 2])),
        ],
        header: Header::new(),
    };
    let bytes = write_fits(&sample_image(), Storage::Float32, &[t.clone(), t.clone()]);
    let tables = read_tables(&bytes).unwrap();
    assert_eq!(tables.len(), 2);
    assert_eq!(tables[0].name, "AGTELEM");
    assert_eq!(tables[0].n_rows(), 2);
    for (name, col) in &t.columns {
        assert_eq!(tables[1].column(name), Some(col), "{name}");
    }
}

#[test]
fn corrupt_input_names_the_problem() {
    let good = write_fits(&sample_image(), Storage::Float32, &[]);
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (vec![], "truncated"),
        (b"hello".to_vec(), "truncated"),
        (vec![b' '; 2880], "not a FITS file"),
        (good[..2880 + 100].to_vec(), "truncated"),
        (handmade(12, 0.0, 1.0, &[0; 8], 2, 2), "BITPIX"),
        (handmade(16, 0.0, 1.0, &[0; 8], 0, 2), "NAXIS1"),
        (handmade(16, 0.0, 1.0, &[0; 8], 100000, 100000), "too large"),
    ];
    for (bytes, needle) in cases {
        let e = read_image(&bytes).unwrap_err().to_string();
        assert!(e.to_lowercase().contains(&needle.to_lowercase()), "{e} should mention {needle}");
    }
    let mut no_naxis = handmade(16, 0.0, 1.0, &[0; 8], 2, 2);
    no_naxis[160..240].copy_from_slice(&[b' '; 80]);
    assert!(read_image(&no_naxis).unwrap_err().to_string().contains("NAXIS"));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, .. ProptestConfig::default() })]

    /// Random bytes and random mutations of a valid file never panic.
    #[test]
    fn reader_never_panics(noise in proptest::collection::vec(any::<u8>(), 0..9000), pos in 0usize..8640, byte in any::<u8>(), cut in 0usize..9000) {
        let _ = read_image(&noise);
        let _ = read_tables(&noise);
        let mut good = write_fits(&sample_image(), Storage::Float32, &[Table { name: "T".into(), columns: vec![("a".into(), Column::F64(vec![1.0]))], header: Header::new() }]);
        let p = pos % good.len();
        good[p] = byte;
        let _ = read_image(&good);
        let _ = read_tables(&good);
        good.truncate(cut.min(good.len()));
        let _ = read_image(&good);
        let _ = read_tables(&good);
    }
}
