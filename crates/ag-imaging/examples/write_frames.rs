//! Write the seeded synthetic frames (and their truth) as FITS + CSV, so that other tools can be
//! measured on exactly the same frames: `cargo run --release -p ag-imaging --example
//! write_frames -- DIR [N]` (then `python3 scripts/compare_sep.py DIR`).

#[path = "../tests/common/frames.rs"]
mod frames;

use ag_imaging::{write_fits, Header, Image, Storage};
use frames::{make, Kind, NX, NY};

fn main() {
    let mut args = std::env::args().skip(1);
    let dir = std::path::PathBuf::from(args.next().expect("usage: write_frames DIR [N]"));
    let n: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(20);
    std::fs::create_dir_all(&dir).expect("create the output directory");
    for (name, kind) in [
        ("sparse", Kind::Sparse),
        ("typical", Kind::Typical),
        ("crowded", Kind::Crowded),
        ("lifu", Kind::Lifu),
        ("mos", Kind::Mos),
    ] {
        for seed in 0..n {
            let f = make(kind, seed);
            let img = Image { nx: NX, ny: NY, data: f.data, header: Header::new() };
            std::fs::write(dir.join(format!("{name}_{seed:03}.fits")), write_fits(&img, Storage::Unsigned16, &[]))
                .expect("write FITS");
            let mut csv = String::from("x,y,flux,peak_snr\n");
            for t in &f.truth {
                csv.push_str(&format!("{},{},{},{}\n", t.x, t.y, t.flux, t.peak_snr));
            }
            std::fs::write(dir.join(format!("{name}_{seed:03}_truth.csv")), csv).expect("write truth");
            if kind == Kind::Lifu {
                let mask = Image {
                    nx: NX,
                    ny: NY,
                    data: f.mask.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect(),
                    header: Header::new(),
                };
                std::fs::write(
                    dir.join(format!("{name}_{seed:03}_mask.fits")),
                    write_fits(&mask, Storage::Unsigned16, &[]),
                )
                .expect("write mask");
            }
        }
    }
}
