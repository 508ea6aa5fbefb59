//! Criterion benchmarks of detection + centroids + FWHM on synthetic 1072 x 977 frames (issue 3
//! targets, one core: 4 ms typical, 15 ms crowded, 0.5 ms for the 8-fibre MOS case).
//!
//! Run: `cargo bench -p ag-imaging --bench detection`.

#[path = "../tests/common/frames.rs"]
mod frames;

use ag_imaging::{measure_fibres, DetectConfig, Detector, FibreRegion};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use frames::{make, Kind, NX, NY};

fn bench(c: &mut Criterion) {
    let mut det = Detector::new(DetectConfig::default());
    for (name, kind) in [
        ("sparse (5 stars)", Kind::Sparse),
        ("typical (40 stars)", Kind::Typical),
        ("crowded (400 stars)", Kind::Crowded),
        ("lifu artefacts (40 stars)", Kind::Lifu),
    ] {
        let f = make(kind, 3);
        let mask = (kind == Kind::Lifu).then_some(f.mask.clone());
        c.bench_function(&format!("detect {name}"), |b| {
            b.iter(|| det.detect(black_box(&f.data), NX, NY, mask.as_deref()).sources.len())
        });
    }
    let f = make(Kind::Mos, 3);
    let regions: Vec<FibreRegion> = f.fibres.iter().map(|&(x, y, radius)| FibreRegion { x, y, radius }).collect();
    let cfg = DetectConfig { threshold_sigma: 3.0, ..DetectConfig::default() };
    c.bench_function("measure_fibres (8 fibres)", |b| {
        b.iter(|| measure_fibres(black_box(&f.data), NX, NY, &regions, &cfg).unwrap().1.len())
    });
    let bytes = ag_imaging::write_fits(
        &ag_imaging::Image { nx: NX, ny: NY, data: f.data.clone(), header: ag_imaging::Header::new() },
        ag_imaging::Storage::Unsigned16,
        &[],
    );
    c.bench_function("read_image 1072x977 u16", |b| {
        b.iter(|| ag_imaging::read_image(black_box(&bytes)).unwrap().data.len())
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
