//! Criterion benchmarks of the matchers (issue 4 targets, one core: typical at most 0.2 ms,
//! crowded at most 5 ms, reference-hash precomputation for 300 stars at most 10 ms).
//!
//! Run: `cargo bench -p ag-match --bench matching`.

#[path = "../tests/common/trials.rs"]
mod trials;

use ag_match::hash::HashIndex;
use ag_match::{MatchConfig, Matcher};
use criterion::{black_box, criterion_group, criterion_main, Criterion};
use trials::{generate, Scenario};

fn bench(c: &mut Criterion) {
    let matcher = Matcher::new(MatchConfig::default());
    for (name, scenario) in [
        ("typical 30 vs 300", Scenario::Typical),
        ("crowded 300 vs 5000", Scenario::Crowded),
        ("off-axis 30 vs 300", Scenario::OffAxis),
        ("sparse 3-5", Scenario::Sparse),
    ] {
        let set: Vec<_> = (0..32).map(|s| generate(scenario, 1000 + s)).collect();
        let mut i = 0;
        c.bench_function(&format!("auto {name}"), |b| {
            b.iter(|| {
                i = (i + 1) % set.len();
                matcher.auto(black_box(&set[i].measured), black_box(&set[i].reference), None).unwrap()
            })
        });
    }
    let typical: Vec<_> = (0..32).map(|s| generate(Scenario::Typical, 2000 + s)).collect();
    let mut i = 0;
    c.bench_function("hash index build, 300 reference stars", |b| {
        b.iter(|| {
            i = (i + 1) % typical.len();
            HashIndex::build(black_box(&typical[i].reference), None, &matcher.config.hash).unwrap()
        })
    });
    let indexes: Vec<_> =
        typical.iter().map(|t| HashIndex::build(&t.reference, None, &matcher.config.hash).unwrap()).collect();
    let mut i = 0;
    c.bench_function("hash match (precomputed index) typical 30 vs 300", |b| {
        b.iter(|| {
            i = (i + 1) % typical.len();
            matcher.hash_with_index(black_box(&typical[i].measured), &typical[i].reference, &indexes[i]).unwrap()
        })
    });
    let pairs: Vec<ag_match::PointPair> = typical[0]
        .measured
        .iter()
        .enumerate()
        .filter_map(|(k, m)| {
            typical[0].truth[k]
                .map(|j| ag_match::PointPair::new(typical[0].reference[j].x, typical[0].reference[j].y, m.x, m.y))
        })
        .collect();
    c.bench_function("rigid fit, 26 pairs", |b| {
        b.iter(|| ag_match::fit_rigid(black_box(&pairs), &ag_match::RigidConfig::default()).unwrap())
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3)).warm_up_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
