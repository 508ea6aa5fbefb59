//! Whatever the input, the matchers return a result or an error, never a panic: coincident
//! points, huge coordinates, empty lists, NaN.

use ag_match::{MatchConfig, MatchError, Matcher, Point};
use proptest::prelude::*;

fn pts(v: &[(f64, f64)]) -> Vec<Point> {
    v.iter().map(|&(x, y)| Point { x, y, mag: None }).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 150, .. ProptestConfig::default() })]

    #[test]
    fn matchers_survive_degenerate_input(
        m in proptest::collection::vec((-1e6f64..1e6, -1e6f64..1e6), 0..12),
        r in proptest::collection::vec((-1e6f64..1e6, -1e6f64..1e6), 0..40),
        dup in 0usize..5,
    ) {
        let mut m = m;
        // Some coincident points.
        for _ in 0..dup {
            if let Some(&p) = m.first() {
                m.push(p);
            }
        }
        let matcher = Matcher::new(MatchConfig::default());
        let (mp, rp) = (pts(&m), pts(&r));
        for res in [matcher.auto(&mp, &rp, None), matcher.vote(&mp, &rp), matcher.hash(&mp, &rp)] {
            let res = res.unwrap();
            prop_assert!(res.false_alarm_probability >= 0.0 && res.false_alarm_probability <= 1.0);
        }
    }
}

#[test]
fn nan_is_an_error_naming_the_point() {
    let matcher = Matcher::new(MatchConfig::default());
    let bad = pts(&[(1.0, f64::NAN)]);
    let good = pts(&[(1.0, 2.0)]);
    assert!(matches!(matcher.auto(&bad, &good, None), Err(MatchError::NonFinite { index: 0, .. })));
    let cfg = MatchConfig { tolerance: -1.0, ..MatchConfig::default() };
    assert!(matches!(Matcher::new(cfg).vote(&good, &good), Err(MatchError::Config(_))));
}
