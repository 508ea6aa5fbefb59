//! FITS from files: the header first, the pixels only when wanted and only as many as declared.
//! A file that is not FITS is refused on its first block, a device on its type, a header that
//! declares more data than the file holds before anything is allocated.

use ag_imaging::{read_header_file, read_image, read_image_file, write_fits, FitsError, Image, Storage};

fn dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("ag-imaging-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_file_reads_as_its_bytes_do_and_the_header_alone_without_its_pixels() {
    let d = dir("roundtrip");
    let mut img =
        Image { nx: 37, ny: 21, data: (0..37 * 21).map(|v| v as f32 * 0.5).collect(), header: Default::default() };
    img.header.set("EXPTIME", ag_imaging::Value::Float(5.0), "s");
    let bytes = write_fits(&img, Storage::Float32, &[]);
    let p = d.join("f.fits");
    std::fs::write(&p, &bytes).unwrap();
    let from_file = read_image_file(&p).unwrap();
    let from_bytes = read_image(&bytes).unwrap();
    assert_eq!((from_file.nx, from_file.ny, &from_file.data), (from_bytes.nx, from_bytes.ny, &from_bytes.data));
    assert_eq!(read_header_file(&p).unwrap().get_f64("EXPTIME"), Some(5.0));
    // A huge frame's header is read without its data: a 16384 x 16384 header on a sparse
    // 1 GiB file (nothing but the header is on disk).
    let mut h = bytes[..2880].to_vec();
    let card = |k: &str, v: &str| format!("{k:<8}= {v:>20}").into_bytes();
    for (k, v) in [("NAXIS1", "16384"), ("NAXIS2", "16384")] {
        let at = h.chunks(80).position(|c| c.starts_with(k.as_bytes())).unwrap() * 80;
        let c = card(k, v);
        h[at..at + c.len()].copy_from_slice(&c);
    }
    let big = d.join("big.fits");
    std::fs::write(&big, &h).unwrap();
    std::fs::OpenOptions::new().write(true).open(&big).unwrap().set_len(2880 + 16384 * 16384 * 4).unwrap();
    let header = read_header_file(&big).unwrap();
    assert_eq!(header.get_f64("NAXIS1"), Some(16384.0));
    // The same header on a short file: refused before any pixel is allocated.
    let short = d.join("short.fits");
    std::fs::write(&short, &h).unwrap();
    match read_image_file(&short) {
        Err(FitsError::Truncated(m)) => assert!(m.contains("the file has 2880"), "{m}"),
        other => panic!("{:?}", other.map(|i| i.nx)),
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn what_is_not_fits_is_refused_at_once() {
    let d = dir("notfits");
    // 1 GiB of zeros (sparse): refused on its first block.
    let p = d.join("zeros.bin");
    std::fs::File::create(&p).unwrap().set_len(1 << 30).unwrap();
    assert!(matches!(read_image_file(&p), Err(FitsError::NotFits(_))));
    assert!(matches!(read_header_file(&p), Err(FitsError::NotFits(_))));
    // A device that never ends.
    match read_image_file(std::path::Path::new("/dev/zero")) {
        Err(FitsError::NotFits(m)) => assert!(m.contains("regular file"), "{m}"),
        other => panic!("{:?}", other.map(|i| i.nx)),
    }
    // A header without END, block after block: refused at the limit.
    let mut endless = b"SIMPLE  =                    T".to_vec();
    endless.resize(2880, b' ');
    let p = d.join("endless.fits");
    let mut body = endless.clone();
    body.extend(std::iter::repeat_n(b' ', 2880 * 1200));
    std::fs::write(&p, &body).unwrap();
    assert!(matches!(read_header_file(&p), Err(FitsError::Unsupported(_))));
    assert!(matches!(read_image_file(std::path::Path::new("/nonexistent.fits")), Err(FitsError::Io(_))));
    let _ = std::fs::remove_dir_all(&d);
}
